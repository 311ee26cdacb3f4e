"""Benchmark: grasps fully verified per second (six pushes), batched Newton on one device vs per-grasp CPU MuJoCo.

    python benchmarks/bench_verify.py --device cuda:0                 # 4096 grasps per hand on the GPU
    python benchmarks/bench_verify.py --device cpu --grasps 4 --cpu-grasps 2 --adapt-iterations 20   # smoke test
    python benchmarks/bench_verify.py --device cuda:0 --variants '[{"contacts_per_world": 64}]' --profile 10

For each hand: grasps are adapted (a short run of the adaptation stage) on a generated object
of --category; then the same verification protocol (D(R,O)'s defaults, ``VerifyConfig``) runs
(a) batched: one Newton model of --grasps worlds, SolverMuJoCo on MuJoCo Warp with Newton's
collision pipeline, the step captured as a CUDA graph, timed on a second batch after a warm-up
batch (so compilation and capture are excluded), and (b) the per-grasp reference: the same
protocol, one grasp at a time, on MuJoCo's C backend (``use_mujoco_cpu``, its own collision;
Newton's state on the same device, copied to MuJoCo every step),
what CPU pipelines such as DexGraspBench run per worker process. Both run in this process;
the reference is timed on --cpu-grasps grasps. Prints a table and writes JSON (--out).
Counting the work: 700 steps x 2 substeps per grasp (sequence mode), fewer with ``verify.early_exit`` (on by
default: a grasp that fails a push is pushed no more; ``pushes a grasp`` says how many were made);
``Msubsteps/s`` counts the substeps the grasps' worlds ran.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np
from bench_common import git_commit


def _grasps(hand, asset, n, iterations, device):
    from cordex_warp.adapt import AdaptConfig, Adapter
    from cordex_warp.contacts import from_regions

    ad = Adapter(hand, [asset], [from_regions(asset)], device, AdaptConfig(iterations=iterations, seed=0))
    r = ad.run(n)
    return r["root_pos"], r["root_quat"], r["q"]


def bench_hand(name, args, device, tmp):
    import warp as wp

    from cordex_warp.hands import export_hand, load_hand
    from cordex_warp.objects import generate_object
    from cordex_warp.scenes.object_usd import write_object_usd
    from cordex_warp.verify import Verifier, VerifyConfig

    hand = load_hand(name)
    asset = generate_object(args.category, 0, 0)
    obj_usd, hand_usd = os.path.join(tmp, f"{asset.name}.usda"), os.path.join(tmp, f"{name}.usda")
    write_object_usd(asset, obj_usd)
    export_hand(hand, "usd", hand_usd)
    n = args.grasps
    rp, rq, q = _grasps(hand, asset, 2 * n, args.adapt_iterations, device)
    base = {"mode": args.mode, **args.verify}
    cfg = VerifyConfig(**base)

    def timed(c, worlds=None):
        t = time.perf_counter()
        v = Verifier(hand, hand_usd, obj_usd, asset, worlds or n, c, device)
        build_s = time.perf_counter() - t
        t = time.perf_counter()
        v.run(rp[:n], rq[:n], q[:n])  # warm-up: compilation, graph capture
        wp.synchronize_device(device)
        warm_s = time.perf_counter() - t
        t = time.perf_counter()
        res = v.run(rp[n:], rq[n:], q[n:])
        wp.synchronize_device(device)
        return v, res, build_s, warm_s, time.perf_counter() - t

    v, res, build_s, warm_s, batch_s = timed(cfg)
    profile = step_profile(v, args.profile, device) if args.profile else None
    worlds = v.worlds
    del v
    variants = []
    for extra in args.variants:  # other settings, the same grasps, one after the other
        extra = dict(extra)
        worlds_v = extra.pop("worlds", None)  # not a setting: the model's worlds, each running grasps in turn
        vv, rr, _, _, bs = timed(VerifyConfig(**{**base, **extra}), worlds_v)
        del vv
        variants.append({"settings": extra, "worlds": worlds_v or n, "batch_s": bs, "grasps_per_s": n / bs, "success": int(rr["success"].sum()),
                         "stable": int(rr["stable"].sum()), "overflow": int((rr["overflow"] != 0).sum()),
                         # the share of grasps with the first configuration's verdicts, and its displacements exactly
                         "same_verdict": float(np.mean((rr["stable"] == res["stable"]) & (rr["success"] == res["success"]))),
                         "same_displacement": bool(np.array_equal(rr["displacement"], res["displacement"], equal_nan=True)),
                         # where both pushed (verify.early_exit pushes a grasp no more once it has failed)
                         "same_pushed_displacement": bool(np.array_equal(*(np.where(rr["pushed"] & res["pushed"], x["displacement"], 0.0)
                                                                           for x in (rr, res)), equal_nan=True)),
                         "pushes_per_grasp": float(rr["pushed"].sum(1).mean())})

    k = min(args.cpu_grasps, n)
    # MuJoCo C steps on the host; Newton's model and state stay on the benchmark's device (a GPU
    # machine's Warp may have no CPU compiler), which adds a small host-device copy per step
    ref = Verifier(hand, hand_usd, obj_usd, asset, 1, VerifyConfig(**{**base, "mode": "sequence", "backend": "mujoco_cpu"}), device)
    ref.run(rp[n:n + 1], rq[n:n + 1], q[n:n + 1])  # warm-up
    t = time.perf_counter()
    ref_stable = []
    for i in range(k):
        ref_stable.append(bool(ref.run(rp[n + i:n + i + 1], rq[n + i:n + i + 1], q[n + i:n + i + 1])["stable"][0]))
    cpu_s = (time.perf_counter() - t) / k
    # steps each grasp's world runs: the pushes it was given (all six in sequence mode without verify.early_exit, one per
    # world in parallel mode)
    steps = cfg.close_steps + (float(res["pushed"].sum(1).mean()) if cfg.mode == "sequence" else 1) * cfg.push_steps
    return {"hand": name, "grasps": n, "worlds": worlds, "mode": str(cfg.mode), "build_s": build_s, "warmup_s": warm_s,
            "batch_s": batch_s, "grasps_per_s": n / batch_s, "pushes_per_grasp": float(res["pushed"].sum(1).mean()),
            "world_substeps_per_s": worlds * steps * cfg.substeps / batch_s,
            "cpu_s_per_grasp": cpu_s, "cpu_grasps_per_s": 1.0 / cpu_s, "speedup": (n / batch_s) * cpu_s,
            "stable": int(res["stable"].sum()), "functional": int(res["functional"].sum()), "success": int(res["success"].sum()),
            "stable_agreement_with_cpu": float(np.mean(np.array(ref_stable) == res["stable"][:k])) if k else None,
            "median_penetration_mm": float(np.median(res["penetration"]) * 1000),
            "overflow": int((res["overflow"] != 0).sum()), "settings": base, "variants": variants, "profile": profile}


def step_profile(v, steps, device):
    """GPU kernel time of ``steps`` simulation steps launched one by one (no graph) after a timed batch:
    per step in total, the launches per step, and the 15 costliest kernels."""
    import warp as wp

    wp.synchronize_device(device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(steps):
        v._step()
    wp.synchronize_device(device)
    results = wp.timing_end()
    agg = {}
    for r in results:
        agg[r.name] = agg.get(r.name, 0.0) + r.elapsed / steps
    total = sum(agg.values())
    return {"steps": steps, "kernels_ms_per_step": total, "launches_per_step": len(results) / steps,
            "top": sorted(agg.items(), key=lambda kv: -kv[1])[:15]}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None)
    ap.add_argument("--hands", default="inspire,shadow")
    ap.add_argument("--category", default="drill")
    ap.add_argument("--grasps", type=int, default=4096, help="grasps per batch (worlds in sequence mode)")
    ap.add_argument("--mode", choices=["sequence", "parallel"], default="sequence")
    ap.add_argument("--cpu-grasps", type=int, default=8, help="grasps the per-grasp CPU MuJoCo reference is timed on")
    ap.add_argument("--adapt-iterations", type=int, default=100)
    ap.add_argument("--verify", default=None, help="JSON VerifyConfig settings over the defaults, for every row")
    ap.add_argument("--variants", default=None, help="JSON list of settings over --verify (and optionally \"worlds\": a model of "
                    "fewer worlds than grasps, each running grasps in turn): each verifies the same grasps "
                    "after the first configuration, timed the same way, with the share of verdicts it shares")
    ap.add_argument("--profile", type=int, default=0, help="kernel-time profile of this many steps after the timed batch (GPU)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    # the settings checked before any work: one argparse error line (exit 2) for bad JSON or settings
    from cordex_warp.config import from_dict
    from cordex_warp.errors import CordexError
    from cordex_warp.verify import VerifyConfig

    try:
        args.verify, args.variants = json.loads(args.verify or "{}"), json.loads(args.variants or "[]")
        if not isinstance(args.verify, dict) or not isinstance(args.variants, list) or not all(isinstance(x, dict) for x in args.variants):
            raise ValueError("--verify takes a JSON object, --variants a JSON list of objects")
        for extra in [{}, *args.variants]:
            worlds = extra.get("worlds", 1)
            if not isinstance(worlds, int) or isinstance(worlds, bool) or not 1 <= worlds <= args.grasps:
                raise ValueError(f"--variants: worlds must be a whole number from 1 to --grasps ({args.grasps}), not {worlds!r}")
            if "worlds" in extra and args.mode == "parallel":
                raise ValueError("--variants: worlds runs grasps in turn, which only sequence mode does")
            from_dict(VerifyConfig, {"mode": args.mode, **args.verify, **{k: v for k, v in extra.items() if k != "worlds"}},
                      "--verify / --variants")
    except (ValueError, TypeError, CordexError) as e:
        ap.error(str(e).splitlines()[0])

    from cordex_warp.warp_setup import init_warp

    device = init_warp(args.device)
    import warp as wp

    with tempfile.TemporaryDirectory() as tmp:
        rows = [bench_hand(h, args, device, tmp) for h in args.hands.split(",")]
    commit = git_commit()
    dev = wp.get_device(device)
    info = {"device": getattr(dev, "name", str(device)), "device_alias": str(device), "date": time.strftime("%Y-%m-%d"),
            "commit": commit, "host": platform.node(), "cpu_count": os.cpu_count(), "rows": rows}
    print(f"\ndevice {info['device']} ({device}), {args.category}, mode {args.mode}, commit {commit}")
    print(f"{'hand':8s} {'grasps':>7s} {'batch s':>8s} {'grasps/s':>9s} {'Msubsteps/s':>11s} {'cpu s/grasp':>11s} "
          f"{'cpu grasps/s':>12s} {'speedup':>8s} {'stable':>7s} {'success':>7s} {'agree':>6s}")
    for r in rows:
        agree = f"{r['stable_agreement_with_cpu']:.2f}" if r["stable_agreement_with_cpu"] is not None else "-"
        print(f"{r['hand']:8s} {r['grasps']:7d} {r['batch_s']:8.2f} {r['grasps_per_s']:9.1f} {r['world_substeps_per_s'] / 1e6:11.3f} "
              f"{r['cpu_s_per_grasp']:11.3f} {r['cpu_grasps_per_s']:12.2f} {r['speedup']:7.1f}x {r['stable']:7d} {r['success']:7d} {agree:>6s}")
    print("speedup = batched grasps/s over one CPU MuJoCo process's grasps/s (one core)")
    for r in rows:
        if r["overflow"]:
            print(f"{r['hand']}: {r['overflow']} grasps overflowed a capacity (counted as failures)")
        for x in r["variants"]:
            print(f"{r['hand']:8s} {json.dumps(x['settings'])}, {x['worlds']} worlds: {x['batch_s']:.2f} s, {x['grasps_per_s']:.1f} "
                  f"grasps/s ({x['grasps_per_s'] / r['grasps_per_s']:.3f}x), stable {x['stable']}, success {x['success']}, "
                  f"overflow {x['overflow']}, same verdicts {x['same_verdict']:.4f}, same displacements {x['same_displacement']} "
                  f"(where both pushed {x['same_pushed_displacement']}), {x['pushes_per_grasp']:.2f} pushes a grasp")
        if r["profile"]:
            p = r["profile"]
            print(f"{r['hand']} profile ({p['steps']} steps, no graph): {p['kernels_ms_per_step']:.3f} ms of kernels, "
                  f"{p['launches_per_step']:.0f} launches per step; " + ", ".join(f"{k} {t:.3f}" for k, t in p["top"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(info, f, indent=1)


if __name__ == "__main__":
    main()
