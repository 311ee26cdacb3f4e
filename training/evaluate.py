"""Evaluation of predictors on a run's held-out objects, the paper's Table I protocol (``cordex eval``).

For every object of the split (default ``test``) of the checkpoint's categories, ``poses``
observations are rendered as in training (the object at a random pose in a 1 m cube, a random
camera looking at it, the checkpoint's image size, camera distances and depth noise); the
predictor gives ``grasps`` grasps per observation, which are taken into the object's frame and
verified in Newton like the data engine's (``cordex verify``: six pushes, the functional and
avoidance checks). Success = stable AND functional AND no avoidance contact. Rows: each checkpoint
(labelled by its variant: the full model, an ablation, the D(R,O) baseline) and the data engine
itself (the run's adapted grasps of the same objects and their verification: what training learns
from). With ``engine_ablations``, two more rows, the paper's data-engine ablations on the same
objects: ``engine: 3D matching`` (the contacts from :func:`cordex_warp.transfer.align_3d` instead
of the 2D transfer) and ``engine: one candidate`` (each fingertip keeps only its first candidate,
the largest cluster: what the transfer gives with K = 1), each adapted with the run's adapt
settings and verified with its verify settings, as the run's own grasps were. Rates come with
Wilson 95 % intervals, since counts per category are small.

Outputs in ``--out``: ``grasps_<label>.npz`` / ``verify_<label>.npz`` (the predicted grasp set and
its verification, for ``cordex view``), ``table.md``, ``table.csv``, ``chart.png``, ``sheet_<label>_<category>.png``
(pictures of predicted grasps, successes first, coloured by the verdict), ``eval.json`` (the
protocol, the commit, every count) and, with ``engine_ablations``, ``engine_3d/`` and ``engine_k1/``
(each ablation's ``contacts/``, ``grasps.npz`` and ``verify.npz``).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from cordex_warp.config import setting, to_dict, validate
from cordex_warp.errors import CordexError


@dataclass(kw_only=True)
class EvalConfig:
    """Settings of predictor evaluation (section ``eval``)."""

    SECTION: ClassVar[str] = "eval"
    split: str = setting("test", help="the run's split whose objects are evaluated (test, val or train)")
    poses: int = setting(4, min=1, max=10000, help="observations (random object pose and camera) per object")
    grasps: int = setting(8, min=1, max=10000, help="grasps predicted per observation")
    seed: int = setting(0, min=0, help="seed of the poses, cameras, point picks and latent samples")
    refine: int = setting(0, min=0, max=100000, help="Adapt-energy refinement iterations of every predicted grasp (0: none)")
    engine_ablations: bool = setting(False, help="also the data engine's ablations on the same objects: contacts from 3D "
                                     "matching instead of the 2D transfer, and one candidate per fingertip (each adapted "
                                     "and verified again with the run's settings)")

    def __post_init__(self):
        validate(self)
        if self.split not in ("train", "val", "test"):
            raise CordexError(f"eval.split {self.split}", "choose train, val or test")


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate k / n (95 % by default); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def _objects(run_path: str, split: str, categories) -> list[dict]:
    from cordex_warp.rundir import RunDir

    run = RunDir.open(run_path, create=False)
    out = [{"id": oid, "category": r["category"], "path": run.path(r["path"])} for oid, r in sorted(run.objects.items())
           if r.get("split") == split and (not categories or r["category"] in categories)]
    if not out:
        raise CordexError(run_path, f"has no {split} objects" + (f" of {', '.join(categories)}" if categories else ""))
    return out


def predict_objects(predictor, objects: list[dict], cfg: EvalConfig, sample_cfg, device=None, progress=None):
    """Predicted grasps on ``objects`` (dicts with id, path): ``cfg.poses`` rendered observations per
    object, ``cfg.grasps`` grasps each, in the object's frame; one grasp set of them all (joined by
    object id) and per grasp its observation index."""
    from cordex_warp.grasps import GraspSet
    from cordex_warp.render import DepthNoise, Renderer, cube_views, rgb_uint8
    from cordex_warp.scenes.object_usd import read_object_usd

    from .predict import refined, to_object_frame
    from .recovery import recovered_grasp_set
    from .refine import RefineConfig

    assets = [read_object_usd(o["path"]) for o in objects]
    renderer = Renderer(assets, device)
    sets, obs_index, k = [], [], 0
    bar = progress(total=len(objects) * cfg.poses, desc="predict", unit="observations") if progress else None
    for i, (o, a) in enumerate(zip(objects, assets)):
        rng = np.random.default_rng([cfg.seed, i])
        views = cube_views([i], cfg.poses, rng, sample_cfg.width, sample_cfg.height, sample_cfg.fov_deg,
                           (sample_cfg.min_distance, sample_cfg.max_distance), objects=[i] * cfg.poses)
        out = renderer.render(views, DepthNoise.preset(sample_cfg.noise.value), seed=int(rng.integers(2 ** 31)), require_visible=False)
        depth, rgb, mask = out["depth"].numpy(), out["rgb"].numpy(), out["mask"].numpy()
        for v in range(cfg.poses):
            obs = {"depth": depth[v], "rgb": rgb_uint8(rgb[v]), "mask": mask[v],
                   "intrinsics": views.intrinsics[v]}
            if not (mask[v] > 0).any():
                continue  # the object left the image (rare at these distances): no observation
            res = predictor(obs, cfg.grasps, seed=cfg.seed * 100003 + k)
            res = to_object_frame(res, views.cam_pose[v], views.instances[v][0][1])
            if cfg.refine:
                res = refined(predictor, res, a, RefineConfig(iterations=cfg.refine), device, seed=k)
            sets.append(recovered_grasp_set(predictor.hand, res, o["path"], predictor.recovery.cfg, asset=a))
            obs_index += [k] * cfg.grasps
            k += 1
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    if not sets:
        raise CordexError("eval", "no observation showed its object")
    return GraspSet.concat(sets), np.asarray(obs_index, np.int64)


def _rates(categories: list[str], ok: dict, cat_of: np.ndarray) -> dict:
    rows = {}
    for c in categories + ["all"]:
        sel = np.ones(len(cat_of), bool) if c == "all" else cat_of == c
        n = int(sel.sum())
        rows[c] = {"n": n, **{k: int(v[sel].sum()) for k, v in ok.items()}}
    return rows


def evaluate(run: str, hand: str, checkpoints: list[str], out: str, cfg: EvalConfig | None = None, device=None, progress=None,
             verify_cfg=None, engine: bool = True) -> dict:
    """The table of ``checkpoints`` (and, with ``engine``, the data engine) on run ``run``'s
    ``cfg.split`` objects for ``hand``; writes the folder ``out`` (see the module) and returns its summary."""
    from cordex_warp.config import from_dict
    from cordex_warp.errors import check_output
    from cordex_warp.verify import VerifyResults, verify_grasp_set
    from cordex_warp.warp_setup import init_warp

    from .predict import Predictor
    from .samples import SampleConfig

    cfg = cfg or EvalConfig()
    device = str(init_warp(device))
    if not checkpoints and not engine:
        raise CordexError("eval", "nothing to evaluate: give --checkpoint, or keep the data engine's row")
    check_output(out, "folder", inputs=(run, *checkpoints))
    predictors, labels = [], []
    cats = None
    for ck in checkpoints:
        p = Predictor(ck, device=device, hand=hand)
        predictors.append(p)
        cats = sorted(p.categories) if cats is None else sorted(set(cats) | set(p.categories))
        label = str(p.model.cfg.variant.value)
        while label in labels:
            label += "'"
        labels.append(label)
        p.sample_cfg = from_dict(SampleConfig, p.settings.get("samples", {}), f"{ck} sample settings")
    objects = _objects(run, cfg.split, cats)
    categories = sorted({o["category"] for o in objects})
    if cfg.engine_ablations:
        _check_ablation_inputs(run, objects)
    os.makedirs(out, exist_ok=True)  # the inputs checked: nothing is left behind when they are refused
    rows, sheets, t0 = {}, {}, time.perf_counter()
    for p, label in zip(predictors, labels):
        gs, _ = predict_objects(p, objects, cfg, p.sample_cfg, device, progress)
        gpath, rpath = os.path.join(out, f"grasps_{label}.npz"), os.path.join(out, f"verify_{label}.npz")
        gs.save(gpath)
        verify_grasp_set(gpath, rpath, verify_cfg, device=device, restart=True, progress=progress)
        res = VerifyResults.load(rpath)
        cat = {o["id"]: o["category"] for o in objects}
        cat_of = np.array([cat[gs.meta["objects"][i]["id"]] for i in gs.arrays["object_index"]])
        rows[label] = _rates(categories, {k: np.asarray(res.arrays[k], bool) for k in ("success", "stable", "functional")}, cat_of)
        sheets[label] = _contact_sheets(out, label, gpath, rpath, categories, cat_of, device)
    if engine:
        ok = {"success": [], "stable": [], "functional": []}
        cat_of = []
        for o in objects:
            gp, vp = (os.path.join(run, d, hand, f"{o['id']}.npz") for d in ("grasps", "verify"))
            if not (os.path.isfile(gp) and os.path.isfile(vp)):
                continue
            res = VerifyResults.load(vp).check_for(gp, vp)
            for k in ok:
                ok[k].append(np.asarray(res.arrays[k], bool))
            cat_of += [o["category"]] * len(res)  # one verdict per grasp of the set (check_for: its SHA-256)
        if cat_of:
            rows["data engine"] = _rates(categories, {k: np.concatenate(v) for k, v in ok.items()}, np.array(cat_of))
    for kind in ENGINE_ABLATIONS if cfg.engine_ablations else ():
        rows[ENGINE_ABLATIONS[kind]] = engine_ablation(run, hand, objects, kind, os.path.join(out, f"engine_{kind}"), device,
                                                       progress, verify_cfg)
    summary = {"run": os.path.abspath(run), "hand": hand, "split": cfg.split, "protocol": to_dict(cfg),
               "checkpoints": dict(zip(labels, map(os.path.abspath, checkpoints))), "categories": categories,
               "objects": [o["id"] for o in objects], "commit": _commit(), "rows": rows, "sheets": sheets,
               "seconds": round(time.perf_counter() - t0, 2)}
    _write_tables(out, summary)
    return summary


ENGINE_ABLATIONS = {"3d": "engine: 3D matching", "k1": "engine: one candidate"}


def ablated_contacts(run, obj: dict, kind: str, transfer_cfg):
    """The contacts of a data-engine ablation for one run object (``id``, ``category``, ``path``):
    ``3d`` aligns the category's ingested demo (the run's ``demos/<category>``) in 3D;
    ``k1`` keeps the first candidate of each finger of the run's own contacts file
    (:func:`_check_ablation_inputs` says whether the run has them)."""
    from cordex_warp.contacts import ContactSet
    from cordex_warp.demo import Demo, IngestedDemo
    from cordex_warp.scenes.object_usd import read_object_usd
    from cordex_warp.transfer import align_3d

    if kind == "3d":
        folder = run.path(os.path.join("demos", obj["category"]))
        return align_3d(Demo.load(folder), IngestedDemo.load(folder), read_object_usd(obj["path"]), transfer_cfg,
                        obj["path"]).contacts
    cs = ContactSet.load(run.path(os.path.join("contacts", f"{obj['id']}.json")))
    fingers = {f: {k: np.asarray(v[k])[:1] for k in ("position", "normal", "confidence")} for f, v in cs.fingers.items()}
    return ContactSet(cs.object_name, fingers, obj["path"], cs.source, {**cs.meta, "k": 1})


def _check_ablation_inputs(run_path: str, objects: list[dict]):
    """The run's files the engine's ablation rows read (each category's ingested demo, each object's
    contacts), checked before anything is written."""
    for o in objects:
        for rel, what in ((os.path.join("demos", o["category"], "ingested.json"), f"ingested demo of '{o['category']}'"),
                          (os.path.join("contacts", f"{o['id']}.json"), f"contacts of object '{o['id']}'")):
            if not os.path.isfile(os.path.join(run_path, rel)):
                raise CordexError(run_path, f"has no {what} ({rel}): --engine-ablations needs the run's demos and contacts stages")


def engine_ablation(run_path: str, hand: str, objects: list[dict], kind: str, out: str, device, progress=None,
                    verify_cfg=None) -> dict:
    """Rates of a data-engine ablation (``kind`` in :data:`ENGINE_ABLATIONS`) on ``objects``: the
    ablated contacts, grasps adapted with the run's adapt settings, verified with ``verify_cfg``
    (default: the run's verify settings, as its own grasps were); files in the folder ``out``
    (``contacts/``, ``grasps.npz``, ``verify.npz``)."""
    from cordex_warp.adapt import adapt_files
    from cordex_warp.grasps import GraspSet
    from cordex_warp.pipeline import RunSettings
    from cordex_warp.rundir import RunDir
    from cordex_warp.verify import VerifyResults, verify_grasp_set

    _check_ablation_inputs(run_path, objects)
    run = RunDir.open(run_path, create=False)
    s = RunSettings.build(run.data.get("settings") or {})
    os.makedirs(os.path.join(out, "contacts"), exist_ok=True)
    cpaths = []
    for o in objects:
        cpaths.append(os.path.join(out, "contacts", f"{o['id']}.json"))
        ablated_contacts(run, o, kind, s.transfer).save(cpaths[-1])
    gpath, rpath = os.path.join(out, "grasps.npz"), os.path.join(out, "verify.npz")
    adapt_files(hand, [o["path"] for o in objects], cpaths, s.adapt.num, gpath, device, s.adapt, progress=progress, restart=True)
    verify_grasp_set(gpath, rpath, verify_cfg or s.verify, device=device, restart=True, progress=progress)
    gs, res = GraspSet.load(gpath), VerifyResults.load(rpath)
    cat = {o["id"]: o["category"] for o in objects}
    cat_of = np.array([cat[gs.meta["objects"][i]["id"]] for i in gs.arrays["object_index"]])
    return _rates(sorted(set(cat.values())), {k: np.asarray(res.arrays[k], bool) for k in ("success", "stable", "functional")}, cat_of)


def _contact_sheets(out: str, label: str, grasps_path: str, results_path: str, categories: list[str], cat_of: np.ndarray,
                    device, per_category: int = 8) -> dict:
    """``sheet_<label>_<category>.png``: pictures of up to ``per_category`` predicted grasps of each
    category (successes first, then stable ones, then the rest), coloured by their verdict."""
    from cordex_warp.snapshot import SnapshotConfig, contact_sheet, snapshot, write_png
    from cordex_warp.verify import VerifyResults

    a = VerifyResults.load(results_path).arrays
    rank = 2 * np.asarray(a["success"], int) + np.asarray(a["stable"], int)
    files = {}
    for c in categories:
        idx = np.nonzero(cat_of == c)[0]
        if not len(idx):
            continue
        pick = idx[np.argsort(-rank[idx], kind="stable")][:per_category]
        s = snapshot(grasps_path, results_path, pick.tolist(), SnapshotConfig(views=1), device=device)
        path = os.path.join(out, f"sheet_{label}_{c}.png")
        write_png(path, contact_sheet(s.images, min(4, len(s.images)), s.labels))
        files[c] = os.path.basename(path)
    return files


def _commit() -> str:
    """The commit of this source tree (``$CORDEX_COMMIT`` when set), or ""."""
    import subprocess

    if os.environ.get("CORDEX_COMMIT"):
        return os.environ["CORDEX_COMMIT"]
    try:
        r = subprocess.run(["git", "-C", os.path.dirname(os.path.abspath(__file__)), "rev-parse", "--short", "HEAD"],
                           capture_output=True, text=True, timeout=10)
        return r.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _write_tables(out: str, s: dict):
    import csv
    import io

    from cordex_warp.npz_io import write_bytes_atomic, write_text_atomic

    from .train import _serialised

    cats = s["categories"] + ["all"]
    md = [f"# {s['hand']} on the {s['split']} split of {os.path.basename(s['run'])} ({len(s['objects'])} objects)", "",
          "Success = stable AND functional AND no avoidance contact; in brackets the Wilson 95 % interval; "
          "stable / functional rates beside.", "",
          "| row | " + " | ".join(cats) + " |", "|---|" + "---|" * len(cats)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["row", "category", "n", "success", "success_rate", "ci_low", "ci_high", "stable_rate", "functional_rate"])
    for label, per in s["rows"].items():
        cells = []
        for c in cats:
            r = per.get(c, {"n": 0, "success": 0, "stable": 0, "functional": 0})
            n = r["n"]
            lo, hi = wilson(r["success"], n)
            rate = lambda k, r=r, n=n: r[k] / n if n else float("nan")  # noqa: E731
            cells.append(f"{100 * rate('success'):.1f} % [{100 * lo:.0f}-{100 * hi:.0f}] (st {100 * rate('stable'):.0f}, "
                         f"fn {100 * rate('functional'):.0f}; n {n})" if n else "-")
            w.writerow([label, c, n, r["success"], f"{rate('success'):.4f}", f"{lo:.4f}", f"{hi:.4f}", f"{rate('stable'):.4f}",
                        f"{rate('functional'):.4f}"])
        md.append(f"| {label} | " + " | ".join(cells) + " |")
    md += ["", f"Protocol: {json.dumps(s['protocol'])}; commit {s['commit'] or 'unknown'}."]
    write_text_atomic(os.path.join(out, "table.md"), "\n".join(md) + "\n")
    write_text_atomic(os.path.join(out, "table.csv"), buf.getvalue())
    write_text_atomic(os.path.join(out, "eval.json"), json.dumps(s, indent=1))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(s["rows"])
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(cats) * max(1, len(labels)) / 2.5, 3.4), dpi=110)
    width = 0.8 / max(1, len(labels))
    for j, label in enumerate(labels):
        per = s["rows"][label]
        rates = [per[c]["success"] / per[c]["n"] if per.get(c, {}).get("n") else 0.0 for c in cats]
        ci = [wilson(per[c]["success"], per[c]["n"]) if per.get(c, {}).get("n") else (0, 0) for c in cats]
        x = np.arange(len(cats)) + (j - (len(labels) - 1) / 2) * width
        ax.bar(x, rates, width, label=label, yerr=np.array([[r - lo for r, (lo, _) in zip(rates, ci)],
                                                           [hi - r for r, (_, hi) in zip(rates, ci)]]), capsize=2)
    ax.set_xticks(np.arange(len(cats)), cats, rotation=20)
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate")
    ax.set_title(f"{s['hand']}: {s['split']} split", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    write_bytes_atomic(os.path.join(out, "chart.png"), _serialised(lambda f: fig.savefig(f, format="png")))
    plt.close(fig)


__all__ = ["ENGINE_ABLATIONS", "EvalConfig", "ablated_contacts", "engine_ablation", "evaluate", "predict_objects", "wilson"]
