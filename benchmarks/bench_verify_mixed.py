"""Benchmark: the main job's verification with per-object batches against batches that span objects.

    python benchmarks/bench_verify_mixed.py --run cordex_out                  # the grasps of a finished `cordex run`, on the CPU
    python benchmarks/bench_verify_mixed.py --run cordex_out --baseline-commit c816d0c   # and the verify code of that commit
    python benchmarks/bench_verify_mixed.py --device cuda:0 --fill 4096       # makes the main job's grasps first; GPU batches
    python benchmarks/bench_verify_mixed.py --device cuda:0 --count 1 --fill 4096 --fill-objects 9 --fill-only   # full batches only
    python benchmarks/bench_verify_mixed.py --count 1 --categories drill,hammer --hands inspire --close-steps 10 --push-steps 5  # smoke

What is timed: the Verify stage's shard function (``verify_shard``: read the grasp sets and objects,
build a model per batch, simulate, judge, write each object's results file) over the same grasps,
laid out two ways, in this one process, after a warm-up (kernel loading and, on a GPU, compilation):

* ``per-object``: one shard and one batch per object and hand (the layout before mixed batching:
  4 worlds per batch in the main job);
* ``mixed``: the objects packed whole into batches of up to ``--batch`` grasps (default: the device's
  default batch, 128 on the CPU, 4096 on a GPU), each world holding its grasp's object;
* ``baseline`` (with ``--baseline-commit``): the per-object layout run by that commit's
  ``cordex_warp/verify.py`` (read with ``git show``), the code before this change.

It checks that both layouts give the same results (verdicts equal, displacements within float
tolerance; on the CPU bit for bit) and prints a table with both rates and their ratio. With
``--fill B`` it also times full batches of B worlds the way a GPU run fills them: one batch of
each of the first --fill-objects objects' grasps tiled to B worlds (the single-object rate)
against one batch of all their grasps tiled to B worlds (the mixed rate), simulation and set-up apart.

Without ``--run`` the main job's grasps are made first in a temporary run folder (``cordex run``'s
stages up to adapt: --count objects of each category, --grasps per object and hand, demo contacts,
``adapt.allow_missing`` on).

Counting the work (the protocol's defaults: 100 closing steps + 6 pushes x 100 steps = 700 steps,
2 substeps each). Per step, whatever the number of worlds: Newton's collision pipeline once and
two MuJoCo Warp solver steps, about 375 kernel launches (Inspire; 392 Shadow, counted by wrapping
``wp.launch``), most of them the Newton solver's iterations (7-8 per substep; the batch iterates
until its slowest world converges, converged worlds return at once). Warp runs each CPU launch on
one core, so on this 2-core CPU a step costs a fixed ~9.6 ms (Inspire) / ~11.5 ms (Shadow) (one
world) plus the worlds' own work, ~0.3 / ~0.75 ms per world on the main job's grasps (most of it
the dense solver's J^T C J and J^T D J over each world's contacts, ~5 / ~14 per world). The main
job: 18 objects x 4 grasps = 72 grasps per hand, 72 x 700 x 2 = 100,800 world-substeps per hand.

* per-object: 36 batches of 4 worlds: 36 x 700 steps x the fixed cost = ~265 s, plus the worlds'
  own work 72 x 700 x (0.3 + 0.75) ms = ~53 s, plus a model build and region samples per batch
  (~0.35 s): ~330 s, ~0.45 grasps/s (measured: 306 s; `cordex run` before this change: 322.6 s).
* mixed, one batch per hand: 2 x 700 x ~10.5 ms = ~15 s fixed + the same ~53 s: the floor is
  ~68 s, ~2.1 grasps/s, 4.5-5x (measured: 65.8 s simulating, 70.5 s in all). From here the
  worlds' own work is the limit: larger batches only add worlds; the two hands' shards on the two
  cores (``--executor processes``) would take the wall time to that of the Shadow's alone.

On a GPU the per-world work runs in parallel, so a batch of 4096 worlds costs about what one world
does until the device fills: there the question is only whether worlds of different objects cost
more than worlds of one (Newton's per-world mesh assets in MuJoCo Warp, the per-world sample
ranges of the region queries) and the per-object set-up (a USD read, a hand-and-object template,
region samples and a mesh per object); ``--fill`` measures both.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np
from bench_common import git_commit

RESULT_KEYS = ("success", "stable", "functional", "avoid_contact", "ejected", "failure")
FLOAT_KEYS = ("displacement", "rotation", "penetration", "finger_distance", "avoid_distance")


def make_run(folder: str, args, device) -> str:
    """The main job's stages up to adapt in ``folder`` (no verify, scenes, render: nothing that needs meshcat)."""
    from cordex_warp.adapt import AdaptConfig
    from cordex_warp.objects import ObjectsConfig
    from cordex_warp.pipeline import RunConfig, RunSettings, run_pipeline

    cats = {"categories": tuple(args.categories.split(","))} if args.categories else {}
    s = RunSettings(run=RunConfig(hands=tuple(args.hands.split(",")), check_newton=False, verify=False, scenes=False,
                                  render=False),
                    objects=ObjectsConfig(count=args.count, **cats),
                    adapt=AdaptConfig(num=args.grasps, allow_missing=True, **({"iterations": args.adapt_iterations}
                                                                              if args.adapt_iterations is not None else {})))
    t = time.perf_counter()
    run_pipeline(folder, s, device=device, log=lambda *a: None)
    print(f"made the grasps in {time.perf_counter() - t:.0f} s: {folder}", flush=True)
    return folder


def scratch_root(run: str, tmp: str) -> str:
    """A job root whose grasps, objects and hands are the run's (links) and whose outputs are its own."""
    root = os.path.join(tmp, "root")
    os.makedirs(root, exist_ok=True)
    for d in ("grasps", "objects", "hands"):
        if not os.path.exists(os.path.join(root, d)):
            os.symlink(os.path.abspath(os.path.join(run, d)), os.path.join(root, d))
    return root


def hand_sets(run: str, hand: str, out: str) -> list[dict]:
    """One set per object of ``run``: its grasp file (all grasps), its object, a results file under ``out``."""
    from cordex_warp.grasps import GraspSet

    man = json.load(open(os.path.join(run, "run.json")))
    sets = []
    for oid in sorted(man["objects"]):
        g = f"grasps/{hand}/{oid}.npz"
        if not os.path.exists(os.path.join(run, g)):
            continue
        n = len(GraspSet.load(os.path.join(run, g)))
        sets.append({"grasps": g, "indices": list(range(n)), "objects": {oid: man["objects"][oid]["path"]},
                     "output": f"{out}/{hand}/{oid}.npz"})
    return sets


def time_shards(fn, shards, root, cfg, device) -> dict:
    from cordex_warp.jobs import ShardContext

    ctx = ShardContext(root, device)
    settings = {"verify": cfg.to_dict()}
    t = time.perf_counter()
    summ = [fn(ctx, s, settings) for s in shards]
    wall = time.perf_counter() - t
    return {"seconds": wall, "shards": len(shards), "grasps": int(sum(s.size for s in shards)),
            "simulate_s": float(sum(x.get("simulate_seconds", 0.0) for x in summ)),
            "build_s": float(sum(x.get("build_seconds", 0.0) for x in summ)),
            "batches": int(sum(x.get("batches", 1) for x in summ)), "success": int(sum(x["success"] for x in summ))}


def baseline_module(commit: str):
    """``cordex_warp/verify.py`` of ``commit`` as a module of the package (its relative imports resolve here)."""
    import importlib.util

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    src = subprocess.run(["git", "-C", here, "show", f"{commit}:cordex_warp/verify.py"], capture_output=True, text=True, check=True).stdout
    path = os.path.join(tempfile.mkdtemp(prefix="verify_baseline_"), "verify_baseline.py")
    with open(path, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location("cordex_warp._verify_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def baseline_shards(sets, hand: str):
    """The per-object shards as that commit's verify stage laid them out (one object each)."""
    from cordex_warp.jobs import Shard

    out = []
    for s in sets:
        (oid, obj), = s["objects"].items()
        args = {"grasps": s["grasps"], "object": obj, "hand_usd": f"hands/{hand}.usda", "hand": hand, "hand_file": None,
                "object_id": oid, "indices": s["indices"], "batch": len(s["indices"]), "record": [], "recordings": {},
                "output": s["output"]}
        out.append(Shard(key=f"{hand}/{oid}", args=args, outputs=(s["output"],), size=len(s["indices"])))
    return out


def compare(root: str, sets_a, sets_b, on_cpu: bool) -> dict:
    """Results of the same grasps from two layouts: verdicts equal, float results' largest difference."""
    from cordex_warp.verify import VerifyResults

    same, worst = True, 0.0
    for a, b in zip(sets_a, sets_b):
        x = VerifyResults.load(os.path.join(root, a["output"])).arrays
        y = VerifyResults.load(os.path.join(root, b["output"])).arrays
        same &= all(np.array_equal(x[k], y[k]) for k in RESULT_KEYS)
        for k in FLOAT_KEYS:
            u, v = np.asarray(x[k], float), np.asarray(y[k], float)
            both = np.isfinite(u) & np.isfinite(v)
            same &= bool(np.array_equal(np.isfinite(u), np.isfinite(v)))
            if both.any():
                worst = max(worst, float(np.abs(u[both] - v[both]).max()))
    return {"verdicts_equal": bool(same), "max_abs_diff": worst, "bitwise": bool(same and worst == 0.0)}


def fill_rates(run: str, hand_name: str, sets, fill: int, k: int, cfg, device) -> dict:
    """Full batches of ``fill`` worlds: one per object of the first ``k`` (its grasps tiled to ``fill``
    worlds), against one batch of those objects' grasps together (tiled likewise, each object's worlds
    consecutive as in the verify job's batches). Simulation
    seconds (the second run of each model: the first captures the graph on a GPU) and build seconds."""
    import warp as wp

    from cordex_warp.grasps import GraspSet
    from cordex_warp.hands import load_hand
    from cordex_warp.scenes.object_usd import read_object_usd
    from cordex_warp.verify import MixedVerifier

    hand = load_hand(hand_name)
    hand_usd = os.path.join(run, "hands", f"{hand_name}.usda")
    objs, grasps = [], []
    for s in sets[:k]:
        (_, obj), = s["objects"].items()
        p = os.path.join(run, obj)
        objs.append((p, read_object_usd(p)))
        grasps.append(GraspSet.load(os.path.join(run, s["grasps"])).within_limits(hand, s["grasps"], clamp=True).arrays)

    def batch(rows):
        # each object's worlds side by side, as the verify job packs objects whole into a batch (interleaved,
        # Newton's builder replicates run by run: 1024 runs of 4 cost 8.4 s more at 4096 worlds on the CPU)
        tiled = sorted((rows[j % len(rows)] for j in range(fill)), key=lambda r: r[0])
        used = list(dict.fromkeys(o for o, _ in tiled))
        rp, rq, q = (np.stack([grasps[o][key][i] for o, i in tiled]) for key in ("root_pos", "root_quat", "q"))
        t = time.perf_counter()
        v = MixedVerifier(hand, hand_usd, [objs[o] for o in used], [used.index(o) for o, _ in tiled], cfg, device)
        build = time.perf_counter() - t
        v.run(rp, rq, q)
        wp.synchronize_device(device)
        t = time.perf_counter()
        v.run(rp, rq, q)
        wp.synchronize_device(device)
        return build, time.perf_counter() - t

    rows = [[(o, i) for i in range(len(grasps[o]["q"]))] for o in range(len(objs))]
    single = [batch(r) for r in rows]
    mixed = batch([x for r in rows for x in r])
    out = {"single-object": {"objects": len(objs), "batches": len(objs), "worlds": fill, "build_s": sum(b for b, _ in single),
                             "simulate_s": sum(t for _, t in single)},
           "mixed": {"objects": len(objs), "batches": 1, "worlds": fill, "build_s": mixed[0], "simulate_s": mixed[1]}}
    for r in out.values():
        r["grasps_per_s"] = r["batches"] * fill / r["simulate_s"]
        r["grasps_per_s_with_build"] = r["batches"] * fill / (r["simulate_s"] + r["build_s"])
    out["ratio"] = out["mixed"]["grasps_per_s"] / out["single-object"]["grasps_per_s"]
    out["ratio_with_build"] = out["mixed"]["grasps_per_s_with_build"] / out["single-object"]["grasps_per_s_with_build"]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None)
    ap.add_argument("--run", default=None, help="a `cordex run` folder with adapted grasps (default: make one)")
    ap.add_argument("--hands", default="inspire,shadow")
    ap.add_argument("--count", type=int, default=2, help="objects per category when making the grasps")
    ap.add_argument("--categories", default=None, help="categories when making the grasps (default: all nine)")
    ap.add_argument("--grasps", type=int, default=4, help="grasps per object and hand when making them")
    ap.add_argument("--adapt-iterations", type=int, default=None, help="when making the grasps (default: AdaptConfig's)")
    ap.add_argument("--batch", type=int, default=None, help="grasps per mixed batch (default: the device's default batch)")
    ap.add_argument("--close-steps", type=int, default=None, help="shorter protocol (default: VerifyConfig's)")
    ap.add_argument("--push-steps", type=int, default=None)
    ap.add_argument("--baseline-commit", default=None, help="also time the per-object layout with this commit's verify code")
    ap.add_argument("--fill", type=int, default=0, help="also time full batches of this many worlds: one object each vs mixed")
    ap.add_argument("--fill-objects", type=int, default=4, help="objects of the --fill comparison")
    ap.add_argument("--fill-only", action="store_true", help="with --fill: only the full batches (not the main job's layouts)")
    ap.add_argument("--out", default=None, help="write the numbers as JSON here")
    args = ap.parse_args()
    if args.fill_only and args.fill < 1:
        ap.error("--fill-only times the full batches: give their size with --fill B")

    from cordex_warp.warp_setup import init_warp

    device = init_warp(args.device)
    import warp as wp

    from cordex_warp.verify import VerifyConfig, default_batch, verify_shard, verify_shards

    steps = {k: v for k, v in (("close_steps", args.close_steps), ("push_steps", args.push_steps)) if v is not None}
    cfg = VerifyConfig(**steps)
    batch = int(args.batch or default_batch(device))
    on_cpu = not wp.get_device(device).is_cuda
    base = baseline_module(args.baseline_commit) if args.baseline_commit else None
    rows, checks, fills = [], {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        run = args.run or make_run(os.path.join(tmp, "run"), args, device)
        root = scratch_root(run, tmp)
        hands = [h for h in args.hands.split(",") if os.path.isdir(os.path.join(run, "grasps", h))]
        # warm-up: kernels loaded (compiled on a GPU) before anything is timed
        warm = hand_sets(run, hands[0], "warm")[:1]
        time_shards(verify_shard, verify_shards(warm, batch, hand=hands[0], hand_usd=f"hands/{hands[0]}.usda"), root,
                    VerifyConfig(close_steps=2, push_steps=1), device)
        if base is not None:
            time_shards(base.verify_shard, baseline_shards(hand_sets(run, hands[0], "warm_base")[:1], hands[0]), root,
                        base.VerifyConfig(close_steps=2, push_steps=1), device)
        for h in hands:
            per = hand_sets(run, h, "per_object")
            if args.fill_only:
                fills[h] = fill_rates(run, h, per, args.fill, args.fill_objects, cfg, device)
                print(f"  {h:8s} fill: {fills[h]['ratio']:.2f} (simulation), {fills[h]['ratio_with_build']:.2f} (with the build)",
                      flush=True)
                continue
            mix = hand_sets(run, h, "mixed")
            n = max(len(s["indices"]) for s in per)
            layouts = [("per-object", verify_shard, verify_shards(per, n, key_prefix=f"{h}/", hand=h, hand_usd=f"hands/{h}.usda"), cfg),
                       ("mixed", verify_shard, verify_shards(mix, batch, key_prefix=f"{h}/", hand=h, hand_usd=f"hands/{h}.usda"), cfg)]
            if base is not None:
                old = hand_sets(run, h, "baseline")
                layouts.insert(0, ("baseline", base.verify_shard, baseline_shards(old, h), base.VerifyConfig(**steps)))
            for mode, fn, shards, c in layouts:
                r = time_shards(fn, shards, root, c, device)
                r.update(hand=h, mode=mode, grasps_per_s=r["grasps"] / r["seconds"])
                rows.append(r)
                print(f"  {h:8s} {mode:10s} {r['shards']:3d} shards {r['batches']:3d} batches {r['seconds']:8.1f} s "
                      f"{r['grasps_per_s']:7.2f} grasps/s", flush=True)
            checks[h] = compare(root, per, mix, on_cpu)
            if base is not None:
                checks[f"{h} (baseline vs mixed)"] = compare(root, old, mix, on_cpu)
            if args.fill:
                fills[h] = fill_rates(run, h, per, args.fill, args.fill_objects, cfg, device)

    dev = wp.get_device(device)
    commit = git_commit()
    print(f"\ndevice {getattr(dev, 'name', str(device))} ({device}), mixed batch {batch}, protocol {cfg.close_steps} + "
          f"{len(cfg.directions)} x {cfg.push_steps} steps x {cfg.substeps} substeps, commit {commit}")
    if rows:
        print(f"{'hand':8s} {'layout':11s} {'shards':>6s} {'batches':>7s} {'grasps':>6s} {'build s':>8s} {'sim s':>8s} {'total s':>8s} "
              f"{'grasps/s':>9s} {'vs per-object':>13s}")
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    totals = []
    for h in (hands + ["all"]) if rows else []:
        mine = [r for r in rows if r["hand"] == h] if h != "all" else None
        if h == "all":
            mine = [{"hand": "all", "mode": m, **{k: sum(r[k] for r in rows if r["mode"] == m)
                                                   for k in ("shards", "batches", "grasps", "build_s", "simulate_s", "seconds")}}
                    for m in modes]
            for r in mine:
                r["grasps_per_s"] = r["grasps"] / r["seconds"]
            totals = mine
        ref = next(r for r in mine if r["mode"] == "per-object")
        for r in mine:
            build = f"{r['build_s']:8.1f}" if r["mode"] != "baseline" else f"{'-':>8s}"
            print(f"{h:8s} {r['mode']:11s} {r['shards']:6d} {r['batches']:7d} {r['grasps']:6d} {build} {r['simulate_s']:8.1f} "
                  f"{r['seconds']:8.1f} {r['grasps_per_s']:9.2f} {r['grasps_per_s'] / ref['grasps_per_s']:12.2f}x")
    t = {r["mode"]: r for r in totals}
    if t:
        line = f"mixed over per-object: {t['mixed']['grasps_per_s'] / t['per-object']['grasps_per_s']:.2f}x"
        if "baseline" in t:
            line += f"; mixed over the baseline commit {args.baseline_commit}: {t['mixed']['grasps_per_s'] / t['baseline']['grasps_per_s']:.2f}x"
        print(line)
    if rows:
        print("build s: models built (templates, finalize, solver, region samples, meshes); sim s: Verifier.run; "
              "total: the shard functions, reading and writing included")
    for h, c in checks.items():
        print(f"same results, {h}: verdicts equal {c['verdicts_equal']}, largest float difference {c['max_abs_diff']:.3g}"
              f"{' (bit for bit)' if c['bitwise'] else ''}")
    for h, f in fills.items():
        print(f"\nfull batches of {args.fill} worlds, {h}, the first {f['mixed']['objects']} objects: one batch per object "
              f"(single-object) against one batch of them all (mixed)")
        print(f"{'layout':14s} {'batches':>7s} {'build s':>8s} {'sim s':>8s} {'grasps/s':>9s} {'with build':>10s}")
        for m in ("single-object", "mixed"):
            r = f[m]
            print(f"{m:14s} {r['batches']:7d} {r['build_s']:8.2f} {r['simulate_s']:8.2f} {r['grasps_per_s']:9.1f} "
                  f"{r['grasps_per_s_with_build']:10.1f}")
        print(f"mixed / single-object: {f['ratio']:.2f} (simulation), {f['ratio_with_build']:.2f} (with the build)")
    if args.out:
        info = {"device": getattr(dev, "name", str(device)), "device_alias": str(device), "date": time.strftime("%Y-%m-%d"),
                "commit": commit, "host": platform.node(), "cpu_count": os.cpu_count(), "batch": batch, "protocol": cfg.to_dict(),
                "rows": rows, "totals": totals, "checks": checks, "fill": fills}
        with open(args.out, "w") as f:
            json.dump(info, f, indent=1, default=str)
    if not all(c["verdicts_equal"] for c in checks.values()):
        sys.exit("the layouts disagree")


if __name__ == "__main__":
    main()
