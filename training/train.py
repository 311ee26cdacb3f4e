"""Training the grasp predictor on a run's verified grasps (``cordex train``).

A training folder (``--out``) holds:

==================  ==========================================================================
``last.pt``         the latest checkpoint: weights, optimiser state, random-number state, step,
                    settings, the hand's D(R,O) cloud (resume from here; ``torch.load`` with
                    ``weights_only=True`` reads it)
``best.pt``         the weights of the lowest validation D error so far (mean |D - D_true| of the
                    prior's predictions on the val split; no optimiser state): what ``cordex predict`` takes
``log.csv``         one row per training step and per validation: step, split, loss terms,
                    D error (mm), learning rate, samples/s
``loss.png``        the loss curves (training and validation)
``train.json``      the settings, the run, the hand, the categories, the objects trained on
==================  ==========================================================================

Every file is written atomically (a temporary name, then a rename). A killed training resumes
from ``last.pt``; the log is cut back to that step, and the batches are a pure function of
(seed, step, rank), so on the CPU a resumed training equals an uninterrupted one. Several GPUs:
``torchrun --nproc_per_node N $(which cordex) train ...`` (DDP, one process per GPU, each drawing
its own batches; rank 0 writes the folder).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import shutil
import time

import numpy as np
import torch

from cordex_warp.config import build, from_dict, to_dict
from cordex_warp.errors import CordexError
from cordex_warp.npz_io import write_bytes_atomic, write_text_atomic

from .settings import Preset, TrainConfig

FORMAT, VERSION = "cordex-predictor", 1
LOG_FIELDS = ("step", "split", "total", "distance", "kl", "pose", "penetration", "importance", "d_err_mm", "lr", "samples_per_s")


# ---------------------------------------------------------------------------------------------- checkpoints
def _serialised(write) -> bytes:
    """The bytes ``write(file)`` writes (a torch checkpoint, a figure), for an atomic write of them."""
    buf = io.BytesIO()
    write(buf)
    return buf.getvalue()


def cloud_to_dict(cloud) -> dict:
    return {"hand": cloud.hand, **{k: torch.as_tensor(np.asarray(getattr(cloud, k))) for k in
                                   ("link", "local", "normal", "canonical", "q_canonical", "links")}}


def cloud_from_dict(d: dict, where: str):
    from .recovery import HandCloud

    try:
        return HandCloud(hand=str(d["hand"]), **{k: d[k].cpu().numpy().astype(np.int64 if k in ("link", "links") else np.float64)
                                                 for k in ("link", "local", "normal", "canonical", "q_canonical", "links")})
    except (KeyError, AttributeError, TypeError) as e:
        raise CordexError(where, f"its hand cloud is incomplete ({e})") from None


def load_checkpoint(path: str) -> dict:
    """A predictor checkpoint (``last.pt``, ``best.pt``), read with ``weights_only=True`` and checked."""
    if not os.path.isfile(path):
        raise CordexError(path, "no such checkpoint")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001  (torch raises many kinds for a corrupt or foreign file)
        raise CordexError(path, f"not a readable checkpoint ({str(e).splitlines()[0][:160] if str(e) else type(e).__name__})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CordexError(path, f"not a cordex predictor checkpoint (format '{ck.get('format') if isinstance(ck, dict) else type(ck).__name__}')")
    if int(ck.get("version", 0)) > VERSION:
        raise CordexError(path, f"checkpoint version {ck.get('version')} is newer than this cordex reads ({VERSION})")
    missing = [k for k in ("hand", "dof", "cloud", "model_config", "model", "step") if k not in ck]
    if missing:
        raise CordexError(path, f"checkpoint lacks {', '.join(missing)}")
    return ck


def build_model(ck: dict, where: str):
    """The model of a checkpoint (weights loaded) and its hand cloud."""
    from .model import GraspPredictor, PredictorConfig

    cloud = cloud_from_dict(ck["cloud"], where)
    cfg = from_dict(PredictorConfig, ck["model_config"], f"{where} model settings")
    model = GraspPredictor(cfg, cloud)
    state = {k: v.float() if torch.is_floating_point(v) else v for k, v in ck["model"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise CordexError(where, f"its weights do not fit its model settings ({str(e).splitlines()[0][:160]})") from None
    return model, cloud


# ---------------------------------------------------------------------------------------------- log
def _read_log(path: str, upto: int) -> list[dict]:
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [r for r in rows if r.get("step", "").isdigit() and int(r["step"]) <= upto]


def _write_log(path: str, rows: list[dict]):
    buf = io.StringIO()
    w = csv.DictWriter(buf, LOG_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def plot_losses(rows: list[dict], path: str, title: str = ""):
    """Loss curves (training: a running mean; validation: points) of a training log into a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), dpi=110)
    for split, style in (("train", "-"), ("val", "o-")):
        rs = [r for r in rows if r["split"] == split]
        if not rs:
            continue
        s = np.array([int(r["step"]) for r in rs])
        for ax, key, label in ((axes[0], "total", "total loss"), (axes[1], "d_err_mm", "D error (mm)")):
            v = np.array([float(r[key]) for r in rs])
            if split == "train" and len(v) > 20:
                k = max(1, len(v) // 50)
                v = np.convolve(v, np.ones(k) / k, mode="valid")
                s2 = s[k - 1:]
            else:
                s2 = s
            ax.plot(s2, v, style, label=split, markersize=3)
            ax.set_xlabel("step")
            ax.set_ylabel(label)
            ax.set_yscale("log")
            ax.grid(alpha=0.3)
            ax.legend()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    write_bytes_atomic(path, _serialised(lambda f: fig.savefig(f, format="png")))
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- training
def _d_error_mm(pred, hand_points) -> float:
    true = torch.cdist(hand_points, pred.anchors)
    return float((pred.D.detach() - true).abs().mean()) * 1000


def _row(step: int, split: str, terms: dict, d_err: float, lr: float, sps: float) -> dict:
    r = {"step": step, "split": split, "d_err_mm": f"{d_err:.4f}", "lr": f"{lr:.3e}", "samples_per_s": f"{sps:.2f}"}
    for k in ("total", "distance", "kl", "pose", "penetration", "importance"):
        v = terms.get(k, 0.0)
        r[k] = f"{float(v.detach() if torch.is_tensor(v) else v):.6g}"
    return r


def _lr(cfg: TrainConfig, step: int) -> float:
    return cfg.lr * min(1.0, (step + 1) / cfg.warmup) if cfg.warmup else cfg.lr


def _dist():
    """(world size, rank, local rank) under torchrun, else (1, 0, 0)."""
    return int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("RANK", 0)), int(os.environ.get("LOCAL_RANK", 0))


def train(run: str, hand_name: str, out: str, cfg: TrainConfig | None = None, sample_cfg=None, model_sets: dict | None = None,
          loss_cfg=None, categories=None, device: str | None = None, restart: bool = False, progress=None) -> dict:
    """Train (or resume) the predictor of ``hand_name`` on run ``run``'s train split into folder ``out``.

    ``model_sets`` are ``--set model.KEY=VALUE`` texts over the preset's settings. A folder holding a training with
    the same settings resumes from its ``last.pt`` (``cfg.steps`` may be raised). Returns a summary."""
    from cordex_warp.hands import load_hand
    from cordex_warp.warp_setup import init_warp

    from .losses import LossWeights, grasp_losses
    from .model import GraspPredictor, PredictorConfig
    from .recovery import RecoveryConfig, hand_cloud
    from .samples import SampleConfig, make_source

    cfg = cfg or TrainConfig()
    sample_cfg = sample_cfg or SampleConfig()
    loss_cfg = loss_cfg or LossWeights()
    world, rank, local = _dist()
    if world > 1:
        import torch.distributed as dist

        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)
        if torch.cuda.is_available():
            device = f"cuda:{local}"
            torch.cuda.set_device(local)
    wdev = init_warp(device)
    tdev = torch.device(str(wdev) if str(wdev).startswith("cuda") else "cpu")
    hand = load_hand(hand_name)
    mcfg = build(PredictorConfig, None, model_sets, base=PredictorConfig.preset(cfg.preset.value))
    cats = sorted(set(categories or ()))
    settings = {"train": to_dict(cfg), "samples": to_dict(sample_cfg), "model": to_dict(mcfg), "loss": to_dict(loss_cfg)}
    last, best = os.path.join(out, "last.pt"), os.path.join(out, "best.pt")
    if rank == 0 and restart and os.path.isdir(out):
        for name in ("last.pt", "best.pt", "log.csv", "loss.png", "train.json"):
            if os.path.exists(os.path.join(out, name)):
                os.remove(os.path.join(out, name))
    ck = load_checkpoint(last) if os.path.isfile(last) else None
    if ck is not None:
        old = {k: dict(ck.get("settings", {}).get(k, {})) for k in settings}
        mine = {k: dict(v) for k, v in settings.items()}
        for k in ("steps", "max_seconds"):  # a resumed training may go further or run longer
            old["train"].pop(k, None)
            mine["train"].pop(k, None)
        if old != mine or ck["hand"] != hand.name or list(ck.get("categories", [])) != cats:
            diff = sorted(f"{s}.{k}" for s in mine for k in set(mine[s]) | set(old.get(s, {})) if mine[s].get(k) != old.get(s, {}).get(k))
            what = ", ".join(diff[:4]) or ("the hand" if ck["hand"] != hand.name else "the categories")
            raise CordexError(out, f"holds a training with other settings ({what}): --restart discards it, or choose another --out")
        cloud = cloud_from_dict(ck["cloud"], last)
    else:
        cloud = hand_cloud(hand, RecoveryConfig(num_points=cfg.hand_points))
    torch.manual_seed(cfg.seed)
    model = GraspPredictor(mcfg, cloud).to(tdev)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best_val = 0, math.inf
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, best_val = int(ck["step"]), float(ck.get("best_val", math.inf))
        torch.set_rng_state(ck["rng"]["torch"])
        if tdev.type == "cuda" and ck["rng"].get("cuda") is not None:
            torch.cuda.set_rng_state(ck["rng"]["cuda"], tdev)
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local] if tdev.type == "cuda" else None)
    train_src = make_source(run, hand, cloud, sample_cfg, mcfg.num_points, tdev, "train", cats, stream=0)
    try:
        val_src = make_source(run, hand, cloud, sample_cfg, mcfg.num_points, tdev, "val", cats, stream=1)
    except CordexError:
        val_src = None  # no val object with a verified grasp: validation is skipped (said in train.json)
    if rank == 0:
        os.makedirs(out, exist_ok=True)  # the run and its grasps checked: nothing is left behind when they are refused
    log_path = os.path.join(out, "log.csv")
    rows = _read_log(log_path, step) if rank == 0 else []
    meta = {"format": FORMAT, "version": VERSION, "run": os.path.abspath(run), "hand": hand.name, "categories": cats,
            "settings": settings, "train_objects": [o.object_id for o in train_src.objects],
            "val_objects": [o.object_id for o in val_src.objects] if val_src else [],
            "validation": "on the run's val split" if val_src else "skipped: no val object has a verified successful grasp",
            "device": str(tdev), "world_size": world}

    def save(path: str, full: bool):
        d = {"format": FORMAT, "version": VERSION, "hand": hand.name, "dof": hand.dof, "cloud": cloud_to_dict(cloud),
             "model_config": to_dict(mcfg), "settings": settings, "categories": cats, "step": step, "best_val": best_val,
             "model": {k: v.detach().cpu() for k, v in model.state_dict().items()}}
        if full:
            d["optimizer"] = opt.state_dict()
            d["rng"] = {"torch": torch.get_rng_state(), "cuda": torch.cuda.get_rng_state(tdev) if tdev.type == "cuda" else None}
        write_bytes_atomic(path, _serialised(lambda f: torch.save(d, f)))

    def validate_now() -> dict:
        if val_src is None:
            return {}
        model.eval()
        agg, n = {}, 0
        with torch.no_grad():
            for k in range(cfg.val_batches):
                b = val_src.batch(k, cfg.batch, 0)
                o = b.obs
                pred = model(o.points, o.normals, o.rgb, o.intrinsics, hand_target=None, sample=False)
                terms = grasp_losses(pred, b.hand_points, cloud, loss_cfg)
                terms["d_err_mm"] = _d_error_mm(pred, b.hand_points)
                for key, v in terms.items():
                    agg[key] = agg.get(key, 0.0) + float(v)
                n += 1
        model.train()
        return {k: v / n for k, v in agg.items()}

    t_start, done_here, seconds = time.perf_counter(), 0, 0.0
    bar = progress(total=cfg.steps, initial=step, desc="train", unit="steps") if progress and rank == 0 else None
    last_val = {}
    model.train()
    out_of_time = False
    while step < cfg.steps and not out_of_time:
        t0 = time.perf_counter()
        b = train_src.batch(step, cfg.batch, rank)
        o = b.obs
        for g in opt.param_groups:
            g["lr"] = _lr(cfg, step)
        pred = net(o.points, o.normals, o.rgb, o.intrinsics, hand_target=b.hand_points)
        terms = grasp_losses(pred, b.hand_points, cloud, loss_cfg)
        total = terms["total"]
        if not bool(torch.isfinite(total)):
            raise CordexError(f"training step {step}", f"the loss is not finite ({', '.join(f'{k} {float(v):.3g}' for k, v in terms.items())})")
        opt.zero_grad(set_to_none=True)
        total.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        dt = time.perf_counter() - t0
        seconds += dt
        step += 1
        done_here += 1
        if rank == 0:
            rows.append(_row(step, "train", terms, _d_error_mm(pred, b.hand_points), _lr(cfg, step - 1), cfg.batch * world / max(dt, 1e-9)))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(total.detach()):.4f}")
        out_of_time = cfg.max_seconds > 0 and time.perf_counter() - t_start >= cfg.max_seconds
        if world > 1:  # every rank stops at the same step
            flag = torch.tensor([float(out_of_time)], device=tdev)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            out_of_time = bool(flag.item() > 0)
        if step % cfg.val_every == 0 or step == cfg.steps or out_of_time:
            last_val = validate_now()
            if rank == 0 and last_val:
                rows.append(_row(step, "val", last_val, last_val["d_err_mm"], _lr(cfg, step - 1), 0.0))
                if last_val["d_err_mm"] < best_val:  # the D error of the prior's predictions: what recovery turns into grasps
                    best_val = last_val["d_err_mm"]
                    save(best, full=False)
        if step % cfg.checkpoint_every == 0 or step == cfg.steps or out_of_time:
            if rank == 0:
                if val_src is None:
                    save(best, full=False)  # without validation the latest weights are the best known
                save(last, full=True)
                _write_log(log_path, rows)
                write_text_atomic(os.path.join(out, "train.json"), json.dumps({**meta, "step": step, "best_val": best_val}, indent=1))
            if world > 1:
                torch.distributed.barrier()
    if bar is not None:
        bar.close()
    if rank == 0:
        if not os.path.isfile(best) and os.path.isfile(last):
            shutil.copyfile(last, best)
        if rows:
            plot_losses(rows, os.path.join(out, "loss.png"), f"{hand.name} {cfg.preset.value} on {os.path.basename(os.path.abspath(run))}")
    if world > 1:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    tr = [r for r in rows if r["split"] == "train"]
    return {"out": out, "hand": hand.name, "step": step, "steps": cfg.steps, "steps_this_run": done_here, "device": str(tdev),
            "world_size": world, "train_objects": len(train_src.objects), "val_objects": len(val_src.objects) if val_src else 0,
            "parameters": int(sum(p.numel() for p in model.parameters())),
            "loss": float(tr[-1]["total"]) if tr else None, "d_err_mm": float(tr[-1]["d_err_mm"]) if tr else None,
            "val": {k: round(float(v), 6) for k, v in last_val.items()}, "best_val": best_val if math.isfinite(best_val) else None,
            "samples_per_s": round(done_here * cfg.batch * world / seconds, 2) if seconds else None,
            "seconds": round(time.perf_counter() - t_start, 2), "finished": step >= cfg.steps}


__all__ = ["Preset", "TrainConfig", "train", "load_checkpoint", "build_model", "plot_losses", "LOG_FIELDS", "FORMAT", "VERSION"]
