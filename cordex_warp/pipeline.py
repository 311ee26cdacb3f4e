"""The main job (``cordex run``): the stages chained on a built-in default.

For now: generate objects of every category, load the hands and run their batched FK on the
device, write everything as USD, and load each USD file back in Newton as a check. Later stages
(transfer, adapt, verify, render, train) extend this job.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import CordexError


def run_default(out: str, count: int = 2, seed: int = 0, categories=None, hands=None, device=None,
                check_newton: bool = True, log=print) -> dict:
    from .hands import export_hand, list_hands, load_hand
    from .kernels.fk import fk
    from .objects import CATEGORIES, generate_batch, resolve_category
    from .warp_setup import init_warp

    device = init_warp(device)
    cats = [resolve_category(c) for c in (categories or CATEGORIES)]
    hand_names = hands or list_hands()
    summary: dict = {"out": out, "seed": seed, "device": str(device), "hands": [], "categories": {},
                     "objects": {"written": 0, "kept": 0}}
    usd_files = []
    os.makedirs(os.path.join(out, "hands"), exist_ok=True)
    for name in hand_names:
        hand = load_hand(name)
        path = os.path.join(out, "hands", f"{hand.name}.usda")
        export_hand(hand, "usd", path)
        usd_files.append(("hand", path))
        res = fk(hand, np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, hand.dof)), device=device)
        tips = res["points"][0, hand.point_slices["fingertip"]]
        mid = hand.fingers.index("middle") if "middle" in hand.fingers else 0
        s = hand.summary()
        summary["hands"].append({"name": hand.name, "dof": hand.dof, "num_joints": s["num_joints"], "usd": path,
                                 "palm_to_middle_tip_m": float(np.linalg.norm(tips[mid])),
                                 "contact_candidates": s["points"]["contact_candidates"]})
        log(f"hand {hand.name}: {hand.dof} DoF -> {path}")
    for c in cats:
        folder = os.path.join(out, "objects", c)
        recs = generate_batch(c, count, seed, folder, progress=lambda r: log(f"  {r['status']:7s} {r['path']}"))
        rows = []
        for r in recs:
            summary["objects"][r["status"]] += 1
            usd_files.append(("object", r["path"]))
            if "regions" not in r:  # kept from an earlier run: read its summary
                from .scenes.object_usd import read_object_usd

                r = {**r, **read_object_usd(r["path"]).summary()}
            rows.append({"path": r["path"], "name": r["name"], "extent_m": r["extent_m"], "mass_kg": r["mass_kg"],
                         "regions": sorted(r["regions"]), "status": r["status"]})
        summary["categories"][c] = rows
    if check_newton:
        summary["newton"] = check_newton_loads(usd_files)
    return summary


def check_newton_loads(files) -> dict:
    """Load every (kind, path) USD file in Newton; raise CordexError naming the first that fails."""
    import newton

    bodies = shapes = 0
    for kind, path in files:
        b = newton.ModelBuilder()
        try:
            b.add_usd(path, floating=False if kind == "hand" else None)
            m = b.finalize(device="cpu")
        except Exception as e:
            raise CordexError(path, f"Newton could not load this {kind}: {e}") from None
        if m.body_count == 0 or m.shape_count == 0:
            raise CordexError(path, f"Newton loaded no bodies/shapes from this {kind}")
        bodies += m.body_count
        shapes += m.shape_count
    return {"loaded": len(files), "bodies": bodies, "shapes": shapes}
