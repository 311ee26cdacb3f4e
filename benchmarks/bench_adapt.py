"""Benchmark: grasp energy + gradient (Warp vs the torch reference) and adaptation throughput.

    python benchmarks/bench_adapt.py --device cuda:0            # the issue's sizes: 4096 grasps, 2048 samples
    python benchmarks/bench_adapt.py --device cpu --grasps 64 --iterations 20 --torch-grasps 64   # smoke test

For each hand: energy + gradient of 4096 grasps on a generated drill sampled with 2048 surface
points, Warp (one CUDA graph: FK, six terms, backward) against the plain torch reference
(:mod:`cordex_warp.adapt_reference`, float32, chunked over grasps) on the same device; their
values are compared on a subset in float64. That energy + gradient is a first evaluation: every keypoint
sphere's inside test queries the mesh, where in the optimiser's loop only the few spheres whose last
query no longer decides do (``ms/it``, one whole iteration of the loop, is the cost there); then
end-to-end adaptation throughput at a realistic
iteration count: grasps returned per second with the default AdaptConfig (oversample 2: twice as
many optimised, those touching without interpenetrating kept first; ``--oversample 1`` to time
the optimisation alone) and the fraction of them that pass the issue's bar ("ok").
Prints a table and writes JSON (--out).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np
from bench_common import git_commit


def _sync(device):
    import warp as wp

    wp.synchronize_device(device)


STEP_KERNELS = ("_step_vec3", "_step_quat", "_step_q", "_resample", "_accept", "_tick")


def _kernel_key(name: str) -> str:
    """A timing record's kernel ("forward kernel _step_q_1a2b3c4d") without its module hash."""
    key = name.split()[-1]
    head, _, tail = key.rpartition("_")
    return head if head and len(tail) == 8 and all(c in "0123456789abcdef" for c in tail) else key


def loop_profile(ad, n, iterations, device):
    """GPU kernel time per iteration inside the optimiser's loop, split into the energy + gradient and the
    optimiser's own step / accept kernels: the same run again (same seed, so the same states) with the loop
    launched without a graph, a few iterations at 10, 50 and 90 % of it timed kernel by kernel. Replaces
    ``ad.timings`` with that run's."""
    import warp as wp

    import cordex_warp.adapt as adapt_mod

    sampled = {int(f * iterations) + k for f in (0.1, 0.5, 0.9) for k in range(3)}
    saved = adapt_mod._repeat
    per_it, calls = [], []

    def repeat(fn, times, use_graph, dev):
        first = not calls  # the loop; later calls (the closing) run as they would
        calls.append(times)
        if not first:
            return saved(fn, times, use_graph, dev)
        for i in range(times):
            if i in sampled:
                wp.synchronize_device(dev)
                wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
                fn()
                wp.synchronize_device(dev)
                per_it.append((i, wp.timing_end()))
            else:
                fn()

    adapt_mod._repeat = repeat
    try:
        ad.run(n, capture=False)
    finally:
        adapt_mod._repeat = saved
    rows, mid = [], {}
    for i, results in per_it:
        if int(0.5 * iterations) <= i < int(0.5 * iterations) + 3:
            for r in results:
                mid[r.name] = mid.get(r.name, 0.0) + r.elapsed / 3
        step = sum(r.elapsed for r in results if _kernel_key(r.name) in STEP_KERNELS)
        total = sum(r.elapsed for r in results)
        rows.append({"iteration": i, "kernels_ms": total, "step_ms": step, "energy_gradient_ms": total - step})
    by = lambda f: [r for r in rows if int(f * iterations) <= r["iteration"] < int(f * iterations) + 3]  # noqa: E731
    medians = {f"energy_gradient_ms_at_{int(f * 100)}": statistics.median(r["energy_gradient_ms"] for r in by(f))
               for f in (0.1, 0.5, 0.9) if by(f)}
    return {"iterations": rows, "kernels_at_50": sorted(mid.items(), key=lambda kv: -kv[1])[:10], **medians}


def bench_hand(hand_name, args, device):
    import torch
    import warp as wp

    from cordex_warp.adapt import AdaptConfig, Adapter, grasp_checks
    from cordex_warp.adapt_reference import TorchEnergy
    from cordex_warp.contacts import from_regions
    from cordex_warp.hands import load_hand
    from cordex_warp.kernels.losses import energy_and_gradient, energy_data, forget_anchors
    from cordex_warp.objects import generate_object

    hand = load_hand(hand_name)
    asset = generate_object(args.category, 0, 0)
    cs = from_regions(asset)
    cfg = AdaptConfig(num_samples=args.samples, iterations=args.iterations, seed=0,
                      **({} if args.oversample is None else {"oversample": args.oversample}))
    ad = Adapter(hand, [asset], [cs], device, cfg)
    n = args.grasps
    obj, rp, rq, q, hs, osel = ad.initial_grasps(n)
    rp = rp * 0.9  # closer to the object, so every term is active
    m = ad.model
    d = energy_data(m, obj, rp, rq, q, hs, osel)
    ones = wp.ones(n, dtype=float, device=device)
    tape = wp.Tape()

    def warp_eval():
        forget_anchors(d)  # every keypoint sphere queried, as in a first evaluation (the optimiser's loop queries few)
        energy_and_gradient(m, d, tape, ones)

    warp_eval()
    _sync(device)
    is_cuda = wp.get_device(device).is_cuda
    graph = None
    if is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            warp_eval()
        graph = cap.graph
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        if graph is not None:
            wp.capture_launch(graph)
        else:
            warp_eval()
        _sync(device)
        times.append(time.perf_counter() - t)
    warp_ms = statistics.median(times) * 1e3
    profile = []
    if is_cuda:  # per-kernel GPU times of one energy + gradient
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        warp_eval()
        wp.synchronize_device(device)
        results = wp.timing_end()
        agg = {}
        for r in results:
            agg[r.name] = agg.get(r.name, 0.0) + r.elapsed
        profile = sorted(agg.items(), key=lambda kv: -kv[1])[:8]
    w_terms = d.terms.numpy()
    w_gq = d.fk.q.grad.numpy()

    # torch reference, same device, float32, energy + gradient chunked over grasps
    tdev = "cuda" if is_cuda else "cpu"
    nt = min(args.torch_grasps, n)
    ref = TorchEnergy(hand, ad.objects.vertices, ad.objects.faces, ad.objects.samples.numpy(), ad.cand_host[0],
                      ad.cand_host[1], ad.weights, ad.cfg.alpha, device=tdev, dtype=torch.float32)

    def T(x, dt=torch.float32):
        return torch.as_tensor(np.asarray(x), device=tdev, dtype=dt)

    def torch_eval(k0, k1, r=ref, dt=torch.float32):
        qt = T(q[k0:k1].astype(np.float32), dt).requires_grad_(True)
        pt = T(rp[k0:k1].astype(np.float32), dt).requires_grad_(True)
        rt = T(rq[k0:k1].astype(np.float32), dt).requires_grad_(True)
        terms = r.terms(pt, rt, qt, T(obj[k0:k1], torch.long), T(hs[k0:k1], torch.long), T(osel[k0:k1], torch.long))
        r.total(terms).sum().backward()
        return terms.detach(), qt.grad

    def torch_all():
        for k in range(0, nt, args.chunk):
            torch_eval(k, min(k + args.chunk, nt))
        if is_cuda:
            torch.cuda.synchronize()

    torch_all()  # warm-up
    ttimes = []
    for _ in range(max(1, args.torch_repeats)):
        t = time.perf_counter()
        torch_all()
        ttimes.append(time.perf_counter() - t)
    torch_ms = statistics.median(ttimes) * 1e3 * (n / nt)  # scaled to the same number of grasps
    # agreement on a subset, reference in float64
    ref64 = TorchEnergy(hand, ad.objects.vertices, ad.objects.faces, ad.objects.samples.numpy(), ad.cand_host[0],
                        ad.cand_host[1], ad.weights, ad.cfg.alpha, device=tdev, dtype=torch.float64)
    k = min(args.check, n)
    t64, g64 = torch_eval(0, k, ref64, torch.float64)
    t64, g64 = t64.cpu().numpy(), g64.cpu().numpy()
    term_err = float(np.abs(w_terms[:k] - t64).max() / max(np.abs(t64).max(), 1e-12))
    grad_err = float(np.linalg.norm(w_gq[:k] - g64) / max(np.linalg.norm(g64), 1e-12))

    # end-to-end adaptation throughput (modules warm from a short run first)
    Adapter(hand, [asset], [cs], device, AdaptConfig(num_samples=args.samples, iterations=3, seed=1)).run(8)
    _sync(device)
    t = time.perf_counter()
    res = ad.run(n)
    _sync(device)
    run_s = time.perf_counter() - t
    opt_s = ad.timings["optimise_s"]
    cd = np.nanmax(res["contact_distance"], axis=1) * 1000
    timings = dict(ad.timings)  # the graph-launched run's (the profile's run below replaces ad.timings)
    loop = loop_profile(ad, n, args.iterations, device) if is_cuda else {}
    return {
        "hand": hand_name, "dof": hand.dof, "grasps": n, "samples": args.samples, "torch_grasps_timed": nt,
        "warp_ms": warp_ms, "torch_ms": torch_ms, "speedup": torch_ms / warp_ms,
        "term_rel_err": term_err, "grad_rel_err": grad_err,
        "iterations": args.iterations, "oversample": cfg.oversample, "adapt_s": run_s, "grasps_per_s": n / run_s, "optimise_s": opt_s,
        "optimised_grasps_per_s": n / opt_s, "ms_per_iteration": timings["loop_s"] / args.iterations * 1e3,
        "init_s": timings["init_s"], "loop_s": timings["loop_s"], "close_s": timings.get("close_s", 0.0), "timings": timings,
        "kernel_profile_ms": profile, "loop_profile": loop,
        # the bar: fingers with targets within 2 mm, < 1 mm interpenetration, joints in limits
        "ok": float(grasp_checks(res).mean()),
        "median_contact_mm": float(np.nanmedian(cd)), "median_penetration_mm": float(np.median(res["penetration"]) * 1000),
        "energy_initial": float(np.median(res["energy_initial"])), "energy_final": float(np.median(res["energy"])),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None)
    ap.add_argument("--hands", default="inspire,shadow")
    ap.add_argument("--category", default="drill")
    ap.add_argument("--grasps", type=int, default=4096)
    ap.add_argument("--samples", type=int, default=2048)
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--oversample", type=int, default=None, help="default: AdaptConfig's (grasps/s counts the grasps kept)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--torch-grasps", type=int, default=4096, help="grasps the torch reference is timed on (time scaled)")
    ap.add_argument("--torch-repeats", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=512)
    ap.add_argument("--check", type=int, default=128)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from cordex_warp.warp_setup import init_warp

    device = init_warp(args.device)
    import warp as wp

    rows = [bench_hand(h, args, device) for h in args.hands.split(",")]
    commit = git_commit()
    info = {"device": wp.get_device(device).name if hasattr(wp.get_device(device), "name") else str(device),
            "device_alias": str(device), "date": time.strftime("%Y-%m-%d"), "commit": commit, "host": platform.node(), "rows": rows}
    print(f"\ndevice {info['device']} ({device}), {args.grasps} grasps, {args.samples} samples, commit {commit}")
    print(f"{'hand':8s} {'warp e+g ms':>12s} {'torch e+g ms':>13s} {'speedup':>8s} {'term err':>9s} {'grad err':>9s} "
          f"{'iters':>6s} {'init s':>7s} {'loop s':>7s} {'ms/it':>6s} {'close s':>7s} {'total s':>8s} {'grasps/s':>9s} "
          f"{'contact mm':>10s} {'pen mm':>7s} {'ok':>5s}")
    for r in rows:
        print(f"{r['hand']:8s} {r['warp_ms']:12.3f} {r['torch_ms']:13.1f} {r['speedup']:7.1f}x {r['term_rel_err']:9.1e} "
              f"{r['grad_rel_err']:9.1e} {r['iterations']:6d} {r['init_s']:7.2f} {r['loop_s']:7.2f} {r['ms_per_iteration']:6.2f} "
              f"{r['close_s']:7.2f} {r['adapt_s']:8.2f} {r['grasps_per_s']:9.0f} {r['median_contact_mm']:10.2f} "
              f"{r['median_penetration_mm']:7.2f} {r['ok']:5.2f}")
    print("grasps/s: grasps returned, end to end (start search, iterations, closing, metrics, selection) over total s; "
          f"oversample {rows[0]['oversample']} (grasps optimised per grasp returned); ok: fraction of the returned grasps with "
          "every finger with a target within 2 mm, < 1 mm interpenetration, joints in limits")
    for r in rows:
        lp = r["loop_profile"]
        if lp:
            print(f"{r['hand']} energy + gradient inside the loop ({r['grasps'] * r['oversample']} grasps; kernel time per iteration, "
                  "median of 3 at 10 / 50 / 90 % of it): " + " / ".join(f"{lp.get(f'energy_gradient_ms_at_{p}', float('nan')):.2f}"
                                                                       for p in (10, 50, 90)) + " ms; at 50 %: "
                  + ", ".join(f"{_kernel_key(k)} {v:.2f}" for k, v in lp["kernels_at_50"]))
    for r in rows:
        if r["kernel_profile_ms"]:
            print(f"{r['hand']} energy+gradient kernels (ms): " + ", ".join(f"{k[:48]} {v:.2f}" for k, v in r["kernel_profile_ms"]))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(info, f, indent=1)


if __name__ == "__main__":
    main()
