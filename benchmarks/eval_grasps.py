"""Grasp quality per category: adapt on every category's default object, verify, and check the verdicts.

    python benchmarks/eval_grasps.py --grasps 24                       # both hands, all categories (CPU: ~15 min)
    python benchmarks/eval_grasps.py --hands inspire --categories drill,hammer --reference-substeps 8
    python benchmarks/eval_grasps.py --objects ycb_drill.usda --compare-default   # an imported object (a real scan)
    python benchmarks/eval_grasps.py --verify '{"second_opinion": true}'   # a success only where MuJoCo C holds it too
    python benchmarks/eval_grasps.py --grasps 8 --seed 0,1,2            # three adaptation seeds: the spread of the counts

A real scan, as a user brings it (the YCB power drill, regions from its README):

    cordex objects import ../shared/meshes/ycb_power_drill/power_drill.obj --category drill --units m \
        --functional trigger=box:0.000,0.008,0.092,0.026,0.036,0.118 \
        --avoid chuck=sphere:0.085,0.068,0.158,0.035 --out ycb_drill.usda

Per hand and category: contacts transferred from the category's built-in demonstration (what
``cordex run`` does; ``--contacts regions`` for the labelled-region oracle), ``--grasps`` adapted grasps (the
default AdaptConfig, ``--iterations``, ``--oversample``); "ok" = every designated finger within
2 mm of the surface with < 1 mm interpenetration; the batched Newton verification (default D(R,O)
protocol) of the grasps and of two bad controls of each (the hand fully opened at the same root
pose; the grasp moved 5 cm further from the object's centre), with the successes under several
initial-penetration limits, and where the grasps were lost (designated fingers on their region at the
grasp as given, then lost while the hand closed; objects moved over 1 cm by the closing); with
``--reference-substeps S`` also the stable flags of MuJoCo C (its own collision detection, one
grasp at a time, S substeps per step: ``cordex_warp.crosscheck.simulate_reference``, what
``cordex crosscheck`` runs on a results file) as an independent check. With several ``--seed`` values every row
is run once per adaptation seed (the starts, candidate draws and Metropolis steps; the objects and contacts stay):
at 8 grasps a category the totals of 72 move by up to 9 between seeds (``benchmarks/NOTES_adapt.md``), so a
change is judged on several. The summary gives each hand's successes per seed, the pooled rate with its Wilson
95 % interval, the weakest category, and whether issue 16's yield goal holds on these rows (>= 60 % of the
grasps, every category >= 40 %, no opened or moved-away control succeeding). This is an evaluation, not a timed
benchmark; it prints a table and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np
from bench_common import git_commit


def _oversample(args) -> dict:
    return {**({} if args.oversample is None else {"oversample": args.oversample}), **json.loads(args.adapt or "{}")}


def contacts_for(a, args, folder: str, cache: dict | None = None):
    """The object's contacts: from its labelled regions, or transferred from the category's built-in
    demo with K candidates per finger (``transfer``: the transfer's K, ``transfer1``: K = 1). With ``cache``
    (object name -> contacts) each object's contacts are made once per run, whatever the hand and seed."""
    if cache is not None:
        if a.name not in cache:
            cache[a.name] = contacts_for(a, args, folder)
        return cache[a.name]
    from cordex_warp.contacts import from_regions

    if args.contacts == "regions":
        return from_regions(a)
    from cordex_warp.demo import Demo, ingest, make_demo
    from cordex_warp.transfer import TransferConfig, TransferMethod, transfer_to_object

    demo = os.path.join(folder, f"demo_{a.category}")
    if not os.path.exists(os.path.join(demo, "ingested.json")):
        make_demo(a.category, demo, device=args.device)
        ingest(demo)
    from cordex_warp.demo import IngestedDemo

    extra = json.loads(getattr(args, "transfer", None) or "{}")
    base = {"transfer1": {"clusters": 1}, "3d": {"method": TransferMethod.ALIGN_3D}}.get(args.contacts, {})
    cfg = TransferConfig(**{**base, **extra})
    return transfer_to_object(Demo.load(demo), IngestedDemo.load(demo), a, cfg, args.device).contacts


def rotated(a, seed: int):
    """``a`` turned by a random rotation (seeded) about its centre: vertices, collision pieces, mass properties."""
    import copy

    from scipy.spatial.transform import Rotation

    R = Rotation.random(random_state=seed).as_matrix()
    b = copy.copy(a)
    b.name = f"{a.name}_rot{seed}"
    b.vertices = a.vertices @ R.T
    b.collision = [c @ R.T for c in a.collision]
    b.compute_mass_properties(a.metadata.get("density", 500.0))
    return b.validate()


def evaluate(hand_name: str, category: str, args, folder: str, obj: tuple | None = None, seed: int = 0,
             contacts: dict | None = None) -> dict:
    """One row: ``category``'s default generated object, or ``obj``: (object file, its asset), an import; adapted
    with the adaptation seed ``seed``; ``contacts``: a cache of the objects' contacts (:func:`contacts_for`)."""
    from cordex_warp.adapt import AdaptConfig, Adapter, grasp_checks
    from cordex_warp.hands import export_hand, load_hand
    from cordex_warp.objects import generate_object
    from cordex_warp.scenes.object_usd import write_object_usd
    from cordex_warp.verify import Verifier, VerifyConfig

    t = time.time()
    h = load_hand(hand_name)
    hand_usd = os.path.join(folder, f"{hand_name}.usda")
    if not os.path.exists(hand_usd):
        export_hand(h, "usd", hand_usd)
    if obj:
        obj_usd, a = obj
    else:
        a = generate_object(category, args.object_seed, args.object_index)
        if args.rotate:
            a = rotated(a, args.object_seed * 1000 + args.object_index)
        obj_usd = os.path.join(folder, f"{a.name}.usda")
        if not os.path.exists(obj_usd):
            write_object_usd(a, obj_usd)
    n = args.grasps
    r = Adapter(h, [a], [contacts_for(a, args, folder, contacts)], args.device,
                AdaptConfig(iterations=args.iterations, seed=seed, allow_missing=True, **_oversample(args),
                            **({"weights": json.loads(args.weights)} if args.weights else {}))).run(n)
    cd = np.nanmax(r["contact_distance"], axis=1)
    ok = grasp_checks(r)  # every designated finger within 2 mm, < 1 mm interpenetration, joints in limits
    v = Verifier(h, hand_usd, obj_usd, a, 3 * n, VerifyConfig(**({"substeps": args.substeps} if args.substeps else {}),
                                                                 **json.loads(args.verify or "{}")), args.device)
    q_open = np.repeat(h.open_pose[None], n, 0)
    # moved away: the palm 5 cm further from the object's centre than in the grasp
    rp = r["root_pos"]
    away = rp + 0.05 * rp / np.maximum(np.linalg.norm(rp, axis=1, keepdims=True), 1e-9)
    res = v.run(np.concatenate([rp, rp, away]), np.concatenate([r["root_quat"]] * 3), np.concatenate([r["q"], q_open, r["q"]]))
    g, o, w = slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n)
    pen = res["penetration"]
    fail = [str(x) for x in res["failure"][g]]
    row = {"hand": hand_name, "category": category, "object": a.name, "seed": seed, "grasps": n, "ok": float(ok.mean()),
           "contact_mm": float(np.nanmedian(cd) * 1000), "penetration_mm": float(np.median(r["penetration"]) * 1000),
           "stable": int(res["stable"][g].sum()), "functional": int(res["functional"][g].sum()),
           "avoid": int(res["avoid_contact"][g].sum()), "success": int(res["success"][g].sum()),
           "opened_success": int(res["success"][o].sum()), "away_success": int(res["success"][w].sum()),
           "ejected": int(res["ejected"][g].sum()), "unstable_first_push": int(sum(f.startswith("unstable:+x") for f in fail)),
           # with verify.second_opinion: grasps the batch held that MuJoCo C did not (they count as failures)
           "second_opinion_rejected": int((res["second_opinion"][g] == 0).sum()),
           "failure": fail,
           # initial penetration (mm) of the grasps judged successful, adapted and opened, for choosing a limit
           "success_penetration_mm": np.round(pen[g][res["success"][g]] * 1000, 2).tolist(),
           "opened_success_penetration_mm": np.round(pen[o][res["success"][o]] * 1000, 2).tolist()}
    # where the grasps were lost: the designated fingers on the functional region at the grasp as given
    # (before any step), then not after the closing; the object moved by the closing itself
    at_grasp = res["functional_at_grasp"][g]
    moved = res["closing_displacement"][g]
    row.update(functional_at_grasp=int(at_grasp.sum()), lost_in_closing=int((at_grasp & ~res["functional"][g]).sum()),
               moved_in_closing=int((moved > 0.01).sum()), closing_moved_mm=float(np.median(moved) * 1000))
    for lim in (1, 2, 3, 5):
        row[f"success_pen{lim}"] = int((res["success"][g] & (pen[g] <= lim * 1e-3)).sum())
        row[f"opened_success_pen{lim}"] = int((res["success"][o] & (pen[o] <= lim * 1e-3)).sum())
    if args.reference_substeps:
        from cordex_warp.crosscheck import simulate_reference

        # the cross-check's reference (cordex crosscheck): MuJoCo C, one grasp at a time, the batched run's protocol
        cs = simulate_reference(h, hand_usd, [(obj_usd, a)], np.zeros(n, np.int64), r["root_pos"], r["root_quat"], r["q"],
                                v.cfg, args.reference_substeps, args.device)["stable"]
        ws = res["stable"][g]
        row.update(reference_stable=int(cs.sum()), both_stable=int((cs & ws).sum()), agree=float(np.mean(cs == ws)),
                   # per adapted grasp, for any penetration limit after the fact
                   per_grasp={"penetration_mm": np.round(pen[g] * 1000, 2).tolist(), "stable": ws.tolist(),
                              "reference_stable": cs.tolist(), "success": res["success"][g].tolist()})
    row["seconds"] = round(time.time() - t, 1)
    return row


def yield_summary(hand: str, rows: list[dict], seeds: list[int]) -> str:
    """One hand's rows: successes per seed, the pooled rate (Wilson 95 % interval), the weakest category, and
    whether issue 16's yield goal holds on them (>= 60 %, every category >= 40 %, no control succeeding)."""
    from cordex_warp.training.evaluate import wilson

    k, n = sum(r["success"] for r in rows), sum(r["grasps"] for r in rows)
    per_seed = [sum(r["success"] for r in rows if r["seed"] == s) for s in seeds]
    per_seed_n = [sum(r["grasps"] for r in rows if r["seed"] == s) for s in seeds]
    cats = {}
    for r in rows:
        c = cats.setdefault(r["category"], [0, 0])
        c[0], c[1] = c[0] + r["success"], c[1] + r["grasps"]
    worst = min(cats, key=lambda c: cats[c][0] / max(cats[c][1], 1))
    controls = sum(r["opened_success"] + r["away_success"] for r in rows)
    lo, hi = wilson(k, n)
    met = n > 0 and k / n >= 0.6 and all(c[0] / max(c[1], 1) >= 0.4 for c in cats.values()) and controls == 0
    return (f"{hand}: successes per seed " + ", ".join(f"{s}: {x} / {m}" for s, x, m in zip(seeds, per_seed, per_seed_n))
            + f"; pooled {k} / {n} = {k / max(n, 1):.0%} (95 % {lo:.0%}-{hi:.0%}); weakest category {worst} "
            f"{cats[worst][0]} / {cats[worst][1]}; controls succeeding {controls}; yield goal (>= 60 %, every category "
            f">= 40 %, no control) {'met' if met else 'not met'}")


def main():
    from cordex_warp.objects.categories import CATEGORIES
    from cordex_warp.warp_setup import init_warp

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hands", default="inspire,shadow")
    ap.add_argument("--categories", default=",".join(sorted(CATEGORIES)))
    ap.add_argument("--grasps", type=int, default=24)
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--oversample", type=int, default=None, help="default: AdaptConfig's")
    ap.add_argument("--seed", default="0", help="adaptation seed, or comma-separated seeds (each row once per seed)")
    ap.add_argument("--weights", default=None, help='JSON energy weights over the defaults, e.g. \'{"fc": 30}\'')
    ap.add_argument("--adapt", default=None, help='JSON AdaptConfig settings over the defaults, e.g. \'{"select_touch": 0.002}\'')
    ap.add_argument("--verify", default=None, help='JSON VerifyConfig settings over the defaults, e.g. \'{"open_clearance": 0.0005}\'')
    ap.add_argument("--transfer", default=None, help='JSON TransferConfig settings over the defaults (with --contacts transfer, transfer1 or 3d), '
                                                     'e.g. \'{"min_cluster_fraction": 0.0}\'')
    ap.add_argument("--object-seed", type=int, default=0, help="generated objects: this seed's stream (0: the default objects)")
    ap.add_argument("--object-index", default="0", help="comma-separated object indices of each category's stream")
    ap.add_argument("--rotate", action="store_true", help="turn each generated object by a random rotation (seeded by its "
                    "seed and index): held-out objects in random orientations")
    ap.add_argument("--substeps", type=int, default=0, help="substeps of the batched verification (0: the protocol's 2)")
    ap.add_argument("--reference-substeps", type=int, default=0, help="also run MuJoCo C with this many substeps (0: off)")
    ap.add_argument("--contacts", choices=["regions", "transfer", "transfer1", "3d"], default="transfer",
                    help="contacts transferred from the category's built-in demo (the data engine's default, K=3; transfer1: "
                         "K=1; 3d: the 3D-matching ablation), or from the labelled regions (an oracle)")
    ap.add_argument("--objects", default=None, help="comma-separated object files (imports, e.g. a real scan) instead of the "
                    "categories' default objects")
    ap.add_argument("--compare-default", action="store_true", help="with --objects: also each object's category's default object")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    try:
        seeds = [int(x) for x in str(args.seed).split(",")]
        if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
            raise ValueError
    except ValueError:
        ap.error(f"--seed {args.seed}: needs distinct integers >= 0, comma-separated")
    args.device = init_warp(args.device)
    jobs = [(cat, None, int(i)) for cat in args.categories.split(",") for i in args.object_index.split(",")]
    if args.objects:
        from cordex_warp.scenes.object_usd import read_object_usd

        jobs = []
        for p in args.objects.split(","):
            a = read_object_usd(p)
            cat = a.category
            jobs += [(cat, (p, a), 0)] + ([(cat, None, 0)] if args.compare_default and (cat, None, 0) not in jobs else [])
    rows, contacts = [], {}  # contacts: made once per object, shared by the hands and seeds
    with tempfile.TemporaryDirectory() as folder:
        for hn in args.hands.split(","):
            for seed in seeds:
                for cat, obj, index in jobs:
                    args.object_index = index
                    rows.append(evaluate(hn, cat, args, folder, obj, seed, contacts))
                    print(json.dumps({k: v for k, v in rows[-1].items() if k != "failure"}), flush=True)
    cols = ["ok", "functional_at_grasp", "lost_in_closing", "moved_in_closing", "stable", "ejected", "success", "opened_success",
            "away_success", "success_pen2", "opened_success_pen2"]
    cols += ["reference_stable", "both_stable", "agree"] if args.reference_substeps else []
    cols += ["second_opinion_rejected"] if json.loads(args.verify or "{}").get("second_opinion") else []
    print(f"\ncommit {git_commit()}, {args.grasps} grasps per category, {args.iterations} iterations, "
          f"oversample {args.oversample or 'default'}, contacts {args.contacts}")
    short = {"functional_at_grasp": "func_at_grasp", "lost_in_closing": "lost_closing", "moved_in_closing": "moved_closing",
             "second_opinion_rejected": "not_in_mujoco_c"}
    print(f"{'hand':8s} {'object':22s} {'seed':>4s} " + " ".join(f"{short.get(c, c):>14s}" for c in cols))
    for r in rows:
        cells = (f"{r[c]:14.2f}" if isinstance(r[c], float) else f"{r[c]:14d}" for c in cols)
        print(f"{r['hand']:8s} {r['object'][:22]:22s} {r['seed']:4d} " + " ".join(cells))
    for hn in args.hands.split(","):
        sel = [r for r in rows if r["hand"] == hn]
        print(f"{hn}: success {sum(r['success'] for r in sel)} / {sum(r['grasps'] for r in sel)}, opened controls judged "
              f"successful {sum(r['opened_success'] for r in sel)}, moved away {sum(r['away_success'] for r in sel)}; "
              + ", ".join(f"<= {k} mm: {sum(r[f'success_pen{k}'] for r in sel)} vs {sum(r[f'opened_success_pen{k}'] for r in sel)}"
                          for k in (1, 2, 3, 5)) + f", mean ok {np.mean([r['ok'] for r in sel]):.2f}; designated fingers on "
              f"their region at the grasp {sum(r['functional_at_grasp'] for r in sel)}, of which lost while closing "
              f"{sum(r['lost_in_closing'] for r in sel)}; object moved > 1 cm by the closing {sum(r['moved_in_closing'] for r in sel)}")
        print(yield_summary(hn, sel, seeds))
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"commit": git_commit(), "date": time.strftime("%Y-%m-%d"), "args": vars(args) | {"device": str(args.device)},
                       "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
