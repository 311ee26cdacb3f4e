"""Transfer throughput: objects per second for the whole transfer (renders on the device, matching
on the CPU), one process against worker processes on every core, side by side on the same machine.

    python benchmarks/bench_transfer.py --objects 32                      # CPU, 2 workers here
    python benchmarks/bench_transfer.py --objects 64 --device cuda:0      # renders on the GPU, a worker per core

The work per object at the defaults: 64 renders of 192 x 192 (2.4 M rays), then per demo frame
(12) silhouette moments and a structure-image correlation against each render (768 pairs) and
three dense DIS flows both ways (72 flows of 192 x 192): the flows dominate, CPU-bound, so the
floor on one core is about the flows' time (~10 ms each, ~0.7 s an object); workers divide it by
the cores. Goal (issue 15): >= 2 objects/s on one GPU machine at the defaults.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_common import git_commit  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--objects", type=int, default=32)
    ap.add_argument("--categories", default="drill,spray_bottle,hammer,glue_gun")
    ap.add_argument("--workers", type=int, default=None, help="default: one per core")
    ap.add_argument("--device", default=None)
    args = ap.parse_args()

    from cordex_warp.demo import make_demo
    from cordex_warp.jobs import LocalExecutor, ProcessExecutor
    from cordex_warp.objects import generate_batch
    from cordex_warp.transfer import TransferConfig, transfer_files
    from cordex_warp.warp_setup import init_warp

    device = init_warp(args.device)
    tmp = tempfile.mkdtemp(prefix="cordex-bench-transfer-")
    cats = args.categories.split(",")
    per = max(1, args.objects // len(cats))
    rows = []
    workers = args.workers or os.cpu_count()
    for cat in cats:
        demo = os.path.join(tmp, "demo_" + cat)
        make_demo(cat, demo, device=device)
        objs = [r["path"] for r in generate_batch(cat, per, 6000, os.path.join(tmp, "objs_" + cat))]
        for name, ex in (("local", LocalExecutor()), (f"processes x{workers}", ProcessExecutor(workers))):
            out = os.path.join(tmp, f"out_{cat}_{name.split()[0]}")
            t = time.perf_counter()
            s = transfer_files(demo, objs, out, TransferConfig(), device=device, executor=ex)
            wall = time.perf_counter() - t
            rows.append((cat, name, len(objs), wall, s["objects_per_s"]))
            print(f"{cat:13s} {name:14s} {len(objs):4d} objects  {wall:7.2f} s  {len(objs) / wall:6.2f} objects/s", flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    import warp as wp

    print(f"\ndevice {wp.get_device(device).name} ({device}), {os.cpu_count()} cores, commit {git_commit()}")
    print(f"{'executor':16s} {'objects':>8s} {'seconds':>8s} {'objects/s':>10s}")
    tot = {}
    for _, name, n, wall, _ in rows:
        a = tot.setdefault(name, [0, 0.0])
        a[0] += n
        a[1] += wall
    for name, (n, wall) in tot.items():
        print(f"{name:16s} {n:8d} {wall:8.2f} {n / wall:10.2f}")
    names = list(tot)
    if len(names) == 2:
        r0, r1 = (tot[k][0] / tot[k][1] for k in names)
        print(f"processes / local: {r1 / r0:.2f}x (whole transfer: renders, view choice, matching, clustering; wall clock, with "
              f"the workers' start)")


if __name__ == "__main__":
    main()
