"""The main job (``cordex run``): the stages chained on a built-in default.

Generate objects of every category, load the hands and run their batched FK on the device, write
everything as USD and load each file back in Newton; then, per object, contacts from its labelled
regions; per hand, adaptation of a few grasps on all objects in one batch, their verification in
Newton (six pushes, functional and avoidance checks), a USD scene of each object's lowest-energy
grasp and a static viewer page coloured by the verification; and a small RGB-D dataset of every
object. Transfer and training will extend this job.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import CordexError


def run_default(out: str, count: int = 2, seed: int = 0, categories=None, hands=None, device=None,
                check_newton: bool = True, grasps: int = 4, iterations: int = 200, views: int = 4, verify: bool = True,
                log=print) -> dict:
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
    objects = [r["path"] for recs in summary["categories"].values() for r in recs]
    if grasps > 0 and objects:
        summary["adapt"] = _adapt_all(out, objects, hand_names, grasps, iterations, seed, device, log, verify)
    if views > 0 and objects:
        from .render import RenderJob, render_dataset

        log(f"rendering {views} views of each of {len(objects)} objects")
        r = render_dataset(RenderJob(objects, views, 128, 128, noise="stereo", shard_size=64, points=1024, seed=seed),
                           os.path.join(out, "renders"), device=device)
        summary["render"] = {k: r[k] for k in ("views", "rendered", "kept", "out", "images_per_s")}
    return summary


def _adapt_all(out, objects, hand_names, grasps, iterations, seed, device, log, verify=True) -> list:
    """Contacts from regions, adaptation per hand (all objects in one batch), verification, scenes, a viewer page."""
    from .adapt import AdaptConfig, adapt_files
    from .contacts import from_regions
    from .grasps import load_grasps
    from .hands import load_hand
    from .scenes.grasp_scene import write_scene_of_grasp
    from .scenes.object_usd import read_object_usd
    from .viewer import SceneView

    cdir = os.path.join(out, "contacts")
    os.makedirs(cdir, exist_ok=True)
    contacts = []
    for p in objects:
        c = os.path.join(cdir, os.path.splitext(os.path.basename(p))[0] + ".json")
        from_regions(read_object_usd(p), p, seed=seed).save(c)
        contacts.append(c)
    rows = []
    for name in hand_names:
        g = os.path.join(out, "grasps", f"{name}.npz")
        log(f"adapting {grasps} {name} grasps on each of {len(objects)} objects ({iterations} iterations)")
        s = adapt_files(name, objects, contacts, grasps, g, device=device,
                        config=AdaptConfig(iterations=iterations, seed=seed, num_samples=1024))
        meta, arr = load_grasps(g)
        hand = load_hand(name)
        ver, ok = None, None
        if verify:
            from .verify import load_results, verify_grasp_set

            res_path = os.path.join(out, "verify", f"{name}.npz")
            log(f"verifying {s['grasps']} {name} grasps in Newton (six pushes each)")
            ver = verify_grasp_set(g, res_path, device=device)
            ok = load_results(res_path)[1]["success"]
            log(f"  {ver['success']} succeed (stable {ver['stable']}, functional {ver['functional']}) -> {res_path}")
        scenes = []
        for o, p in enumerate(objects):
            mine = np.nonzero(arr["object_index"] == o)[0]
            best = int(mine[np.argmin(arr["energy"][mine])])
            scene = os.path.join(out, "scenes", name, f"{meta['objects'][o]['name']}.usda")
            write_scene_of_grasp(scene, hand, os.path.join(out, "hands", f"{name}.usda"), p, arr, best, hand_contacts=False)
            scenes.append(scene)
        view = SceneView()
        first = np.nonzero(arr["object_index"] == 0)[0]
        view.add_object(read_object_usd(objects[0]))
        view.add_grasps(hand, arr["root_pos"][first], arr["root_quat"][first], arr["q"][first], None if ok is None else ok[first])
        page = view.write_html(os.path.join(out, "views", f"{name}_{meta['objects'][0]['name']}.html"))
        rows.append({"hand": name, "grasps": s["grasps"], "out": g, "contact_distance_mm": s["contact_distance_mm"],
                     "penetration_mm": s["penetration_mm"], "seconds": s["seconds"], "scenes": len(scenes), "view": page,
                     "verify": None if ver is None else {k: ver[k] for k in ("out", "stable", "functional", "success", "grasps_per_s")}})
    return rows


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
