"""Benchmark: the grasp predictor's inference per observation, end to end, and training samples/s
with on-the-fly rendering against reading render shards, on one device.

    python benchmarks/bench_predict.py --device cuda:0                                  # random weights, both hands
    python benchmarks/bench_predict.py --device cuda:0 --checkpoint T/best.pt           # a trained model
    python benchmarks/bench_predict.py --device cuda:0 --run RUN --train-steps 50       # and the training table

Inference (goal <= 0.1 s per observation on one H100; the paper: 0.92 s Shadow, 0.36 s Inspire on an
RTX 4090, distance matrix + grasp optimisation): from an observation as a camera gives it (depth,
RGB, mask, intrinsics as NumPy arrays on the host) to ``--num`` recovered grasps ready to verify
(root pose and joint angles within limits, on the host): point picking and depth normals, the
network (K latent samples), multilateration, per-link Kabsch and IK. Rendering the observation is
not timed. Timed after ``--warmup`` calls, the median of ``--repeats``; with random weights the IK
runs its full iteration budget more often than with a trained model (an upper bound).

Training (with ``--run``): ``--train-steps`` optimiser steps of the same model on the run's verified
grasps, with samples rendered on the device every batch (``samples.source=render``) and with the
same objects' views read from render shards (``dataset``; the shards are rendered first, into a
temporary folder, and that time is reported beside, not inside, the step rate).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_common import git_commit  # noqa: E402

PAPER_S = {"shadow": 0.92, "inspire": 0.36}


def _sync(dev):
    if str(dev).startswith("cuda"):
        torch.cuda.synchronize()


def _random_checkpoint(hand_name: str, preset: str, hand_points: int, folder: str) -> str:
    from cordex_warp.config import to_dict
    from cordex_warp.hands import load_hand
    from cordex_warp.training.model import GraspPredictor, PredictorConfig
    from cordex_warp.training.recovery import RecoveryConfig, hand_cloud
    from cordex_warp.training.train import FORMAT, VERSION, cloud_to_dict

    hand = load_hand(hand_name)
    cloud = hand_cloud(hand, RecoveryConfig(num_points=hand_points))
    cfg = PredictorConfig.preset(preset)
    torch.manual_seed(0)
    model = GraspPredictor(cfg, cloud)
    path = os.path.join(folder, f"{hand_name}_{preset}.pt")
    torch.save({"format": FORMAT, "version": VERSION, "hand": hand.name, "dof": hand.dof, "cloud": cloud_to_dict(cloud),
                "model_config": to_dict(cfg), "step": 0, "model": model.state_dict()}, path)
    return path


def inference_rows(args, tmp) -> list[dict]:
    from cordex_warp.objects import generate_object
    from cordex_warp.scenes.object_usd import write_object_usd
    from cordex_warp.training.predict import Predictor, render_observation

    rows = []
    obj = os.path.join(tmp, "drill.usda")
    write_object_usd(generate_object("drill", 0, 0), obj)
    obs = render_observation(obj, np.array([0, 0, 0, 1.0, 0, 0, 0]), width=args.width, height=args.height, device=args.device)
    for hand in args.hands:
        for preset in args.presets:
            ck = args.checkpoint if args.checkpoint else _random_checkpoint(hand, preset, args.hand_points, tmp)
            p = Predictor(ck, device=args.device)
            if p.hand.name != hand:
                continue
            for _ in range(args.warmup):
                p(obs, args.num)
            _sync(p.device)
            ts, tm, tr, iters = [], [], [], []
            for r in range(args.repeats):
                t0 = time.perf_counter()
                res = p(obs, args.num, seed=r)
                ts.append(time.perf_counter() - t0)
                tm.append(res["seconds_model"])
                tr.append(res["seconds_recovery"])
                iters.append(float(np.mean(res["iterations"])))
            s = statistics.median(ts)
            rows.append({"hand": hand, "preset": "trained" if args.checkpoint else preset, "params": sum(q.numel() for q in p.model.parameters()),
                         "N": p.model.cfg.num_points, "Nk": p.model.cfg.num_sampled, "P": len(p.cloud.link), "K": args.num,
                         "total_s": s, "model_s": statistics.median(tm), "recovery_s": statistics.median(tr),
                         "ik_iters": statistics.median(iters), "paper_s": PAPER_S.get(hand), "speedup": PAPER_S.get(hand, np.nan) / s})
            if args.checkpoint:
                break
    return rows


def training_rows(args, tmp) -> list[dict]:
    from cordex_warp.hands import load_hand
    from cordex_warp.render import RenderConfig, render_dataset
    from cordex_warp.training.losses import LossWeights, grasp_losses
    from cordex_warp.training.model import GraspPredictor, PredictorConfig
    from cordex_warp.training.recovery import RecoveryConfig, hand_cloud
    from cordex_warp.training.samples import DatasetSamples, RenderedSamples, SampleConfig, verified_grasps

    rows = []
    for hand_name in args.hands:
        hand = load_hand(hand_name)
        objs = verified_grasps(args.run, hand, "train")
        cloud = hand_cloud(hand, RecoveryConfig(num_points=args.hand_points))
        mcfg = PredictorConfig.preset(args.presets[0])
        scfg = SampleConfig(width=args.width, height=args.height)
        folder = os.path.join(tmp, f"renders_{hand_name}")
        t0 = time.perf_counter()
        render_dataset([o.path for o in objs], folder, RenderConfig(views=args.views, width=args.width, height=args.height,
                                                                    shard_size=args.views), device=args.device)
        render_s = time.perf_counter() - t0
        for name in ("render", "dataset"):
            src = (RenderedSamples(objs, hand, cloud, scfg, mcfg.num_points, args.device) if name == "render" else
                   DatasetSamples(folder, objs, hand, cloud, scfg, mcfg.num_points, args.device))
            torch.manual_seed(0)
            model = GraspPredictor(mcfg, cloud).to(src.device)
            opt = torch.optim.Adam(model.parameters(), 1e-4)
            t_sample = t_step = 0.0
            for step in range(args.train_steps + 2):
                _sync(src.device)
                a = time.perf_counter()
                b = src.batch(step, args.batch)
                _sync(src.device)
                m = time.perf_counter()
                o = b.obs
                pred = model(o.points, o.normals, o.rgb, o.intrinsics, hand_target=b.hand_points)
                loss = grasp_losses(pred, b.hand_points, cloud, LossWeights())["total"]
                opt.zero_grad()
                loss.backward()
                opt.step()
                _sync(src.device)
                e = time.perf_counter()
                if step >= 2:  # warm-up: kernel compilation, allocator
                    t_sample += m - a
                    t_step += e - a
            n = args.train_steps * args.batch
            rows.append({"hand": hand_name, "source": name, "objects": len(objs), "batch": args.batch, "steps": args.train_steps,
                         "samples_s": n / t_step, "sampling_ms": 1000 * t_sample / args.train_steps,
                         "step_ms": 1000 * t_step / args.train_steps,
                         "pre_s": render_s if name == "dataset" else 0.0})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--checkpoint", default=None, help="a trained best.pt (default: random weights of each --presets)")
    ap.add_argument("--hands", default="inspire,shadow")
    ap.add_argument("--presets", default="small,default")
    ap.add_argument("--hand-points", type=int, default=512)
    ap.add_argument("--num", type=int, default=8, help="grasps per observation")
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--run", default=None, help="a run directory with verified grasps: also time training")
    ap.add_argument("--train-steps", type=int, default=30)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--views", type=int, default=16, help="views per object rendered into shards for the dataset source")
    args = ap.parse_args()
    from cordex_warp.warp_setup import init_warp

    args.device = str(init_warp(args.device))
    args.hands = [h for h in args.hands.split(",") if h]
    args.presets = [p for p in args.presets.split(",") if p]
    dev_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "cpu"
    print(f"device {dev_name} ({args.device}), commit {git_commit()}, torch {torch.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        rows = inference_rows(args, tmp)
        print("\ninference per observation (observation on the host -> recovered grasps on the host)")
        print(f"{'hand':8s} {'preset':8s} {'params':>10s} {'N':>5s} {'Nk':>5s} {'P':>4s} {'K':>3s} {'total s':>8s} {'model s':>8s} "
              f"{'recov s':>8s} {'IK it':>6s} {'paper s':>8s} {'vs paper':>8s}")
        for r in rows:
            print(f"{r['hand']:8s} {r['preset']:8s} {r['params']:10,d} {r['N']:5d} {r['Nk']:5d} {r['P']:4d} {r['K']:3d} "
                  f"{r['total_s']:8.4f} {r['model_s']:8.4f} {r['recovery_s']:8.4f} {r['ik_iters']:6.1f} {r['paper_s']:8.2f} "
                  f"{r['speedup']:7.1f}x")
        if args.run:
            rows = training_rows(args, tmp)
            print(f"\ntraining steps, preset {args.presets[0]}: samples rendered every batch vs read from shards")
            print(f"{'hand':8s} {'source':8s} {'objects':>7s} {'batch':>5s} {'steps':>5s} {'samples/s':>10s} {'sample ms':>10s} "
                  f"{'step ms':>8s} {'shards s':>9s}")
            for r in rows:
                print(f"{r['hand']:8s} {r['source']:8s} {r['objects']:7d} {r['batch']:5d} {r['steps']:5d} {r['samples_s']:10.1f} "
                      f"{r['sampling_ms']:10.2f} {r['step_ms']:8.1f} {r['pre_s']:9.1f}")
            for h in args.hands:
                rr = {r["source"]: r for r in rows if r["hand"] == h}
                if len(rr) == 2:
                    print(f"{h}: on-the-fly / shards samples/s = {rr['render']['samples_s'] / rr['dataset']['samples_s']:.2f}x")


if __name__ == "__main__":
    main()
