"""Transfer quality: the built-in demo of each category carried to held-out generated objects.

Per category: the built-in demonstration (``cordex demo make``, ingested), then ``--objects``
generated objects of seeds the demo was not made from, each moved to a random orientation and
position (as a scanned mesh arrives). The ground truth is the demo's authoring applied to each
object (:func:`cordex_warp.demo.authored_contacts`), which transfer never reads. Side by side on
the same objects:

- ``2d``: the transfer (2D matching, back-projection, 3D clustering), K candidates per finger;
- ``3d``: what one-shot 3D matching amounts to (``transfer.method=3d``, :func:`cordex_warp.transfer.align_3d`):
  the demo's point cloud aligned to the object by PCA (axes signed by third moments, scaled by the
  RMS radius), each contact's nearest point;
- ``identity``: the transfer to the demo's own object (at a random pose);
- ``chance``: K random surface points per finger.

Per category and finger: top-1 and any-of-top-K hit rate of the designated fingers (a candidate
within 5 mm of the object's functional region), the error in mm of the top-1 candidate to the
ground-truth point, PCK at 0.05 and 0.1 of the bounding-box diagonal (every finger), and how
well the confidences rank the candidates (the share where the most confident is the closest).

    python benchmarks/eval_transfer.py --objects 4                 # every category, CPU
    python benchmarks/eval_transfer.py --categories drill --objects 8 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_common import git_commit  # noqa: E402

HIT_MM = 5.0
HELD_OUT_SEED = 5000  # evaluation objects: never the demo's seed (cordex_warp.demo.DEMO_SEED) nor a tuning seed


def moved(asset, rng):
    """A copy of ``asset`` at a random orientation and position, and the transform (R, t)."""
    import copy

    from cordex_warp.transforms import quat_to_mat

    q = rng.normal(size=4)
    R = quat_to_mat(q / np.linalg.norm(q))
    t = rng.uniform(-0.2, 0.2, 3)
    out = copy.deepcopy(asset)
    out.vertices = asset.vertices @ R.T + t
    out.collision = [c @ R.T + t for c in asset.collision]
    out.center_of_mass = asset.center_of_mass @ R.T + t
    return out, R, t


def score(cands: dict, confs: dict | None, gt: dict, target, designated, diag) -> dict:
    """Per finger: top-1 / any hit (designated), top-1 error mm, PCK, confident-is-closest."""
    import trimesh

    func = target.region_mask("functional")
    fmesh = trimesh.Trimesh(target.vertices, target.faces[func], process=False) if func.any() else None
    rows = {}
    for f, g in gt.items():
        c = cands.get(f)
        if c is None or len(c) == 0:
            rows[f] = {"missing": True, "designated": f in designated}
            continue
        c = np.asarray(c).reshape(-1, 3)
        err = np.linalg.norm(c - g, axis=1)
        row = {"missing": False, "designated": f in designated, "err_mm": 1000 * float(err[0]),
               "pck05": bool(err[0] <= 0.05 * diag), "pck10": bool(err[0] <= 0.1 * diag)}
        if f in designated and fmesh is not None:
            _, dreg, _ = trimesh.proximity.closest_point(fmesh, c)
            row["hit1"] = bool(dreg[0] * 1000 <= HIT_MM)
            row["hitk"] = bool((dreg * 1000 <= HIT_MM).any())
        if confs is not None and len(c) > 1:
            row["confident_is_closest"] = bool(int(np.argmax(confs[f])) == int(np.argmin(err)))
        rows[f] = row
    return rows


def run(args):
    from cordex_warp.demo import DEMO_SEED, Demo, authored_contacts, ingest, make_demo
    from cordex_warp.objects import CATEGORIES, generate_object
    from cordex_warp.transfer import TransferConfig, align_3d, load_matcher, transfer_to_object
    from cordex_warp.warp_setup import init_warp

    device = init_warp(args.device)
    cats = args.categories.split(",") if args.categories else list(CATEGORIES)
    cfg = TransferConfig(matcher=args.matcher, views=args.views, size=args.size, clusters=args.k,
                         **({} if args.min_cluster_fraction is None else {"min_cluster_fraction": args.min_cluster_fraction}))
    matcher = load_matcher(cfg)
    rng = np.random.default_rng(args.seed)
    tmp = tempfile.mkdtemp(prefix="cordex-eval-transfer-")
    results, timing = {}, []
    for cat in cats:
        folder = os.path.join(tmp, cat)
        make_demo(cat, folder, device=device)
        ing = ingest(folder)
        demo = Demo.load(folder)
        designated = CATEGORIES[cat].designated_fingers
        targets = [("2d", generate_object(cat, HELD_OUT_SEED + i, 0)) for i in range(args.objects)]
        targets.append(("identity", generate_object(cat, DEMO_SEED, 0)))
        rows = {"2d": [], "3d": [], "identity": [], "chance": []}
        for kind, obj in targets:
            target, R, t = moved(obj, rng)
            gt = {f: c["position"] @ R.T + t for f, c in authored_contacts(obj).items()}
            diag = float(np.linalg.norm(target.vertices.max(0) - target.vertices.min(0)))
            tt = time.perf_counter()
            res = transfer_to_object(demo, ing, target, cfg, device, matcher)
            timing.append(time.perf_counter() - tt)
            fingers = res.contacts.fingers
            rows[kind].append(score({f: c["position"] for f, c in fingers.items()}, {f: c["confidence"] for f, c in fingers.items()},
                                    gt, target, designated, diag))
            if kind == "2d":
                b = {f: c["position"] for f, c in align_3d(demo, ing, target).contacts.fingers.items()}
                rows["3d"].append(score(b, None, gt, target, designated, diag))
                from cordex_warp.geometry import surface_samples

                rp, _, _ = surface_samples(target.vertices, target.faces, 64, seed=int(rng.integers(1 << 30)))
                chance = {f: rp[rng.choice(len(rp), args.k, replace=False)] for f in gt}
                rows["chance"].append(score(chance, None, gt, target, designated, diag))
        results[cat] = rows
        print(f"{cat}: {summary_line(rows, designated)}", flush=True)
    return results, timing, cfg


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else float("nan")


def aggregate(rows: list, fingers=None, key="hit1") -> float:
    vals = [r[f].get(key) for r in rows for f in r if (fingers is None or f in fingers) and not r[f]["missing"] and key in r[f]]
    missing = [1 for r in rows for f in r if (fingers is None or f in fingers) and r[f]["missing"] and key.startswith("hit")]
    return _mean([float(v) for v in vals] + [0.0] * len(missing))


def summary_line(rows, designated):
    parts = []
    for kind in ("2d", "3d", "identity", "chance"):
        r = rows[kind]
        parts.append(f"{kind} top1 {aggregate(r, designated, 'hit1'):.2f} topK {aggregate(r, designated, 'hitk'):.2f} "
                     f"err {_mean([x[f].get('err_mm') for x in r for f in x]):.1f} mm")
    return "; ".join(parts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--categories", default=None)
    ap.add_argument("--objects", type=int, default=4, help="held-out objects per category")
    ap.add_argument("--matcher", default="flow")
    ap.add_argument("--views", type=int, default=64)
    ap.add_argument("--size", type=int, default=192)
    ap.add_argument("--k", type=int, default=3)
    ap.add_argument("--min-cluster-fraction", type=float, default=None,
                    help="transfer.min_cluster_fraction (default: the transfer's): smaller clusters are discarded as outliers")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    from cordex_warp.objects import CATEGORIES

    t0 = time.time()
    results, timing, cfg = run(args)
    print(f"\ncommit {git_commit()}, {args.objects} held-out objects per category (random poses), matcher {args.matcher}, "
          f"{args.views} views of {args.size} px, K={args.k}; {np.mean(timing):.2f} s per object")
    print(f"{'category':13s} {'method':9s} {'top1':>5s} {'topK':>5s} {'err mm':>7s} {'pck05':>6s} {'pck10':>6s} {'conf':>5s}")
    table = {}
    for cat, rows in results.items():
        des = CATEGORIES[cat].designated_fingers
        for kind, r in rows.items():
            row = {"top1": aggregate(r, des, "hit1"), "topK": aggregate(r, des, "hitk"),
                   "err_mm": _mean([x[f].get("err_mm") for x in r for f in x]),
                   "pck05": aggregate(r, None, "pck05"), "pck10": aggregate(r, None, "pck10"),
                   "conf": aggregate(r, None, "confident_is_closest")}
            table.setdefault(cat, {})[kind] = row
            print(f"{cat:13s} {kind:9s} {row['top1']:5.2f} {row['topK']:5.2f} {row['err_mm']:7.1f} {row['pck05']:6.2f} "
                  f"{row['pck10']:6.2f} {row['conf']:5.2f}")
    for kind in ("2d", "3d", "identity", "chance"):
        m = {k: float(np.nanmean([table[c][kind][k] for c in table])) for k in ("top1", "topK", "err_mm", "pck05", "pck10")}
        print(f"{'mean':13s} {kind:9s} {m['top1']:5.2f} {m['topK']:5.2f} {m['err_mm']:7.1f} {m['pck05']:6.2f} {m['pck10']:6.2f}")
    print(f"done in {time.time() - t0:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"commit": git_commit(), "args": vars(args), "table": table, "results": results,
                       "seconds_per_object": float(np.mean(timing))}, f, indent=1)


if __name__ == "__main__":
    main()
