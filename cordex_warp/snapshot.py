"""Pictures of grasps: the hand on its object, rendered headlessly by the Warp ray-caster.

Each hand link's collision primitives (capsules, boxes, spheres) are meshed once with trimesh and
placed at the link's forward-kinematics pose in the object frame; the object keeps its own face
colours (its functional and avoidance regions as the asset colours them). The hand is coloured
by its verification verdict when results are given: green success, orange stable but not a
success (not functional, or touching an avoidance region), red unstable; grey without results.

Cameras look at the centre of the hand and object from ``views`` directions spread around the
object's vertical (Z) axis, starting beside the hand (``azimuth_deg`` from the direction from the
object to the hand) or from a fixed direction of the object frame, and stand back just far enough
that every vertex of both lies in the picture (less a border of ``margin``). The light comes from
over the camera's shoulder. All views of all grasps go to one :meth:`Renderer.render` call where
they fit in ``batch_pixels``.

>>> from cordex_warp.snapshot import snapshot_images, write_contact_sheet
>>> images = snapshot_images("grasps.npz", "results.npz", indices=[0, 3])  # (H, W, 3) uint8 each
>>> write_contact_sheet("grasps.npz", "sheet.png", "results.npz", max_grasps=8)
"""

from __future__ import annotations

import dataclasses
import os
import sys
from dataclasses import dataclass
from typing import ClassVar, Sequence

import numpy as np

from .config import Choice, setting, validate
from .errors import CordexError, check_output
from .npz_io import write_bytes_atomic
from .transforms import mat_to_quat, quat_to_mat

# verdict -> hand colour (RGB in [0, 1])
VERDICT_COLORS = {
    "success": (0.10, 0.78, 0.22),
    "stable": (1.00, 0.55, 0.05),
    "unstable": (0.88, 0.08, 0.08),
    "unverified": (0.62, 0.62, 0.64),
}
BACKGROUND = (0.97, 0.97, 0.97)


class Azimuth(Choice):
    HAND = "hand"  # the first view azimuth_deg around Z from the direction object -> hand
    OBJECT = "object"  # the first view azimuth_deg around Z from the object's +X


class Pick(Choice):
    FIRST = "first"  # the first grasps, in file order
    BEST = "best"  # successes, then stable, then the rest; each by least largest push displacement


@dataclass(kw_only=True)
class SnapshotConfig:
    """Settings of grasp pictures (``--set snapshot.KEY=VALUE``)."""

    SECTION: ClassVar[str] = "snapshot"
    views: int = setting(2, min=1, max=12, help="pictures per grasp, from directions spread around the object's Z axis")
    width: int = setting(320, min=32, max=4096, help="picture width, pixels")
    height: int = setting(240, min=32, max=4096, help="picture height, pixels")
    fov_deg: float = setting(40.0, min=5.0, max=120.0, option="--fov", help="vertical field of view, degrees")
    elevation_deg: float = setting(25.0, min=-85.0, max=85.0, help="camera height above the horizontal through the target, degrees")
    azimuth_deg: float = setting(90.0, min=-360.0, max=360.0, help="azimuth of the first view, degrees (from what --azimuth-from says)")
    azimuth_from: Azimuth = setting(Azimuth.HAND, choices=Azimuth,
                                    help="hand: azimuths from the direction object -> hand (side views); object: from the object's +X")
    margin: float = setting(0.06, min=0.0, max=0.45, help="border left free on each side, fraction of the picture")
    ambient: float = setting(0.4, min=0.0, max=1.0, help="ambient light share of the shading")
    outline: bool = setting(True, help="darken the hand's silhouette and inner edges (it stays visible on an object of its colour)")
    max_grasps: int = setting(16, min=1, max=1024, help="grasps on a contact sheet when no indices are given")
    pick: Pick = setting(Pick.FIRST, choices=Pick, help="which grasps a contact sheet shows when no indices are given")
    columns: int = setting(0, min=0, max=64, help="pictures per row of a contact sheet (0: as many grasps' views as make it about square)")
    batch_pixels: int = setting(2_000_000, min=1, cli=False, help="pixels rendered per ray-caster call (about 48 bytes of buffers each)")
    clamp: bool = setting(False, help="clamp joint values outside the hand's limits (with a warning) instead of refusing, "
                                      "as verify, view and export-usd --clamp do")

    def __post_init__(self):
        validate(self)


@dataclass
class _Mesh:
    """The minimal asset :class:`~cordex_warp.render.Renderer` takes: a coloured mesh with no regions."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray

    def region_mask(self, kind: str) -> np.ndarray:
        return np.zeros(len(self.faces), bool)


@dataclass
class Snapshot:
    """Pictures of grasps: ``images[k]`` (H, W, 3) uint8 is view ``view[k]`` of grasp ``grasp[k]``
    of the file ``file[k]`` (index into ``grasps_paths``); ``hand_mask[k]`` (H, W) bool where the
    hand is seen, ``object_mask[k]`` where the object is; ``cam_pose`` (K, 7) camera-to-object-frame
    (position + wxyz, OpenCV camera) and ``intrinsics`` (K, 4) fx, fy, cx, cy; ``verdict[k]`` one of
    :data:`VERDICT_COLORS`' keys; ``labels[k]`` the text a contact sheet writes on it."""

    grasps_paths: list
    images: list
    file: np.ndarray
    grasp: np.ndarray
    view: np.ndarray
    verdict: list
    labels: list
    hand_mask: np.ndarray
    object_mask: np.ndarray
    cam_pose: np.ndarray
    intrinsics: np.ndarray


# ------------------------------------------------------------------------------------------ inputs
def _paths(x, what: str) -> list:
    if x is None:
        return []
    if isinstance(x, (str, os.PathLike)):
        return [os.fspath(x)]
    out = [os.fspath(p) for p in x]
    if not out:
        raise CordexError(what, "no files given")
    return out


def _warn_stderr(message: str):
    print(f"warning: {message}", file=sys.stderr)


def _load(grasps_paths: list, results_paths: list, clamp: bool = False, warn=_warn_stderr) -> list:
    """Per grasp set: (path, GraspSet, hand, verdict per grasp, worst displacement per grasp). Joint
    values outside the hand's limits are refused, or with ``clamp`` clamped to them (``warn`` told),
    as verify, view and export-usd do."""
    from .grasps import GraspSet
    from .verify import VerifyResults, _resolve_hand

    if results_paths and len(results_paths) != len(grasps_paths):
        raise CordexError("--results", f"{len(results_paths)} results files for {len(grasps_paths)} grasp sets (one each, in order)")
    sets = []
    for k, gp in enumerate(grasps_paths):
        if not os.path.isfile(gp):
            raise CordexError(gp, "no such grasp set file")
        gs = GraspSet.load(gp)
        hand = _resolve_hand(gs.meta, None, gp)[0]
        if gs.arrays["q"].shape[1] != hand.dof:
            raise CordexError(gp, f"grasps have {gs.arrays['q'].shape[1]} joints, hand '{hand.name}' has {hand.dof}")
        gs = gs.within_limits(hand, gp, clamp, warn)
        n = len(gs)
        verdict = np.array(["unverified"] * n, dtype=object)
        worst = np.full(n, np.inf)
        if results_paths:
            rp = results_paths[k]
            if not os.path.isfile(rp):
                raise CordexError(rp, "no such verification results file")
            res = VerifyResults.load(rp).check_for(gp, rp)
            a = res.arrays
            gi = np.asarray(a["grasp_index"], np.int64)
            if len(gi) and (gi.min() < 0 or gi.max() >= n):
                raise CordexError(rp, f"results of grasp {int(gi.max() if gi.max() >= n else gi.min())}, but {gp} holds {n} grasps: "
                                      "results of another grasp set")
            ok, stable = np.asarray(a["success"], bool), np.asarray(a["stable"], bool)
            verdict[gi] = np.where(ok, "success", np.where(stable, "stable", "unstable"))
            disp = np.asarray(a["displacement"], np.float64).reshape(len(gi), -1)
            pushed = np.asarray(a["pushed"], bool).reshape(disp.shape)  # verify.early_exit: the others were not pushed
            disp = np.where(pushed, disp, 0.0)
            worst[gi] = np.where(np.isfinite(disp).all(1), np.nan_to_num(disp, nan=np.inf).max(1, initial=0.0), np.inf)
            for j, r in zip(gi, np.asarray(a["failure"]).astype(str)):
                if verdict[j] == "stable":  # why a stable grasp failed: not functional, avoid contact, penetration
                    why = [w.split(":")[0].replace("_", " ") for w in r.split(";") if w]
                    verdict[j] = "stable, " + (" + ".join(why) or "not a success")
        sets.append((gp, gs, hand, verdict, worst))
    return sets


def _select(sets: list, indices, limit: int | None, pick: Pick) -> list:
    """(set k, grasp i) pairs: ``indices`` into the grasps of all sets in order, or the first / best ``limit``."""
    items = [(k, i) for k, s in enumerate(sets) for i in range(len(s[1]))]
    if not items:
        raise CordexError(sets[0][0] if len(sets) == 1 else "grasp sets", "holds no grasps")
    if indices is None:
        if pick == Pick.BEST:
            rank = {"success": 0, "unstable": 2, "unverified": 3}
            items.sort(key=lambda t: (rank.get(sets[t[0]][3][t[1]], 1), sets[t[0]][4][t[1]], t))
        return items[:limit] if limit else items
    idx = np.asarray(indices).reshape(-1)
    if len(idx) == 0:
        raise CordexError("--index", "no grasps chosen")
    if not np.issubdtype(idx.dtype, np.integer):
        raise CordexError(f"--index {idx.tolist()}", "grasp indices must be integers")
    bad = idx[(idx < 0) | (idx >= len(items))]
    if len(bad):
        where = sets[0][0] if len(sets) == 1 else f"the {len(sets)} grasp sets"
        raise CordexError(f"grasp index {int(bad[0])}", f"out of range: {where} hold(s) {len(items)} grasps (0..{len(items) - 1})")
    return [items[int(i)] for i in idx]


# ------------------------------------------------------------------------------------------ meshes
def link_meshes(hand) -> dict:
    """{link index: (vertices (V, 3) link frame, faces (F, 3))} of every link with collision geometry."""
    import trimesh

    parts: dict = {}
    for g in hand.geoms:
        if g.kind == "capsule":
            m = trimesh.creation.capsule(height=2.0 * float(g.size[1]), radius=float(g.size[0]), count=[16, 16])
        elif g.kind == "box":
            m = trimesh.creation.box(extents=2.0 * np.asarray(g.size[:3], np.float64))
        elif g.kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=2, radius=float(g.size[0]))
        else:
            raise CordexError(f"hand '{hand.name}' link '{hand.links[g.link].name}'", f"cannot draw collision geometry of kind '{g.kind}'")
        parts.setdefault(g.link, []).append((g.pose.apply(np.asarray(m.vertices)), np.asarray(m.faces, np.int64)))
    out = {}
    for link, ps in parts.items():
        offs = np.cumsum([0] + [len(v) for v, _ in ps])
        out[link] = (np.concatenate([v for v, _ in ps]), np.concatenate([f + o for (_, f), o in zip(ps, offs)]))
    return out


# ------------------------------------------------------------------------------------------ cameras
def _camera(points: np.ndarray, toward: np.ndarray, cfg: SnapshotConfig, k: np.ndarray):
    """Camera pose (7) looking at the centre of ``points``' bounding box from direction ``toward``
    (unit, from the target to the eye), as close as keeps every point inside the picture's border."""
    from .render import look_at

    c = 0.5 * (points.min(0) + points.max(0))
    r = float(np.linalg.norm(points - c, axis=1).max())
    pose = look_at(c + toward * max(r, 1e-3) * 3.0, c)
    R = quat_to_mat(pose[3:])  # columns: camera x, y, z in the object frame
    loc = (points - c) @ R  # camera-axis coordinates about the target
    tx = (0.5 - cfg.margin) * cfg.width / k[0]
    ty = (0.5 - cfg.margin) * cfg.height / k[1]
    # a point at depth D + z needs |x| <= tx (D + z) and |y| <= ty (D + z)
    dist = float(np.max(np.maximum(np.abs(loc[:, 0]) / tx, np.abs(loc[:, 1]) / ty) - loc[:, 2]))
    dist = max(dist, 1.05 * r, 1e-3)
    return np.concatenate([c - R[:, 2] * dist, pose[3:]])


def _directions(cfg: SnapshotConfig, hand_dir: np.ndarray) -> np.ndarray:
    """``views`` unit directions (target -> eye) at the configured elevation, spread in azimuth."""
    base = 0.0
    if cfg.azimuth_from == Azimuth.HAND and np.hypot(hand_dir[0], hand_dir[1]) > 1e-9:
        base = float(np.arctan2(hand_dir[1], hand_dir[0]))
    az = base + np.deg2rad(cfg.azimuth_deg) + 2 * np.pi * np.arange(cfg.views) / cfg.views
    el = np.deg2rad(cfg.elevation_deg)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full_like(az, np.sin(el))], 1)


# ------------------------------------------------------------------------------------------ render
def snapshot(grasps_path, results_path=None, indices=None, config: SnapshotConfig | None = None, device=None,
             limit: int | None = None, warn=_warn_stderr) -> Snapshot:
    """Pictures of grasps with everything known about them (:class:`Snapshot`).

    ``grasps_path`` is a grasp set file or a list of them (one hand or several), ``results_path``
    its verification results (a list, one per grasp set, in order) or None; ``indices`` index the
    grasps of all sets in order (default: all, or the first / best ``limit`` as ``config.pick``
    says). Errors name the input: a missing file, results of another grasp set, an index out of
    range, a missing or changed object file, joint values outside the hand's limits (unless
    ``config.clamp``: then they are clamped, and ``warn`` is told)."""
    import warp as wp

    from .render import Renderer, ViewBatch, intrinsics_from_fov
    from .scenes.object_usd import read_object_usd
    from .verify import check_grasp_objects
    from .warp_setup import init_warp

    cfg = config or SnapshotConfig()
    gpaths = _paths(grasps_path, "grasp sets")
    if not gpaths:
        raise CordexError("grasp sets", "no files given")
    sets = _load(gpaths, _paths(results_path, "--results"), cfg.clamp, warn)
    items = _select(sets, indices, limit, cfg.pick)
    device = init_warp(device)

    # renderer assets; index[("object", file) | ("link", hand, link, verdict)] -> asset index
    assets, index, object_key = [], {}, {}  # object_key[(grasp set, object id)] -> ("object", file)

    obj_verts, meshes_of = {}, {}
    k_int = intrinsics_from_fov(cfg.width, cfg.height, cfg.fov_deg)
    inst, cams, lights, file_, grasp_, view_, verdicts, labels = [], [], [], [], [], [], [], []
    for k, i in items:
        gp, gs, hand, verdict, _ = sets[k]
        o = gs.meta["objects"][int(gs.arrays["object_index"][i])]
        if (k, o["id"]) not in object_key:  # checked per grasp set, read once per file
            okey = ("object", os.path.realpath(check_grasp_objects(gs, gp, {o["id"]})[o["id"]]))
            if okey not in index:
                a = read_object_usd(okey[1])
                index[okey] = len(assets)
                assets.append(a)
                obj_verts[okey] = np.asarray(a.vertices, np.float64)
            object_key[(k, o["id"])] = okey
        okey = object_key[(k, o["id"])]
        if hand.name not in meshes_of:
            meshes_of[hand.name] = link_meshes(hand)
        meshes = meshes_of[hand.name]
        if not meshes:
            raise CordexError(f"hand '{hand.name}'", "has no collision geometry to draw")
        v = verdict[i]
        vkey = v.split(",")[0]
        R, P = hand.fk_numpy(gs.arrays["root_pos"][i][None], gs.arrays["root_quat"][i][None], gs.arrays["q"][i][None])
        entries = [(index[okey], np.array([0, 0, 0, 1.0, 0, 0, 0]))]
        pts = [obj_verts[okey]]
        for link, (lv, lf) in meshes.items():
            lkey = ("link", hand.name, link, vkey)
            if lkey not in index:
                index[lkey] = len(assets)
                assets.append(_Mesh(f"{hand.name}/{hand.links[link].name}", lv, lf, np.tile(VERDICT_COLORS[vkey], (len(lf), 1))))
            entries.append((index[lkey], np.concatenate([P[0, link], mat_to_quat(R[0, link])])))
            pts.append(lv @ R[0, link].T + P[0, link])
        pts = np.concatenate(pts)
        hand_dir = pts[len(obj_verts[okey]):].mean(0) - 0.5 * (obj_verts[okey].min(0) + obj_verts[okey].max(0))
        for j, d in enumerate(_directions(cfg, hand_dir)):
            cam = _camera(pts, d, cfg, k_int)
            Rc = quat_to_mat(cam[3:])
            light = -Rc[:, 2] - 0.6 * Rc[:, 1] + 0.35 * Rc[:, 0]  # from behind the camera, above and right of it
            inst.append(entries)
            cams.append(cam)
            lights.append(light / np.linalg.norm(light))
            file_.append(k)
            grasp_.append(i)
            view_.append(j)
            verdicts.append(v)
            labels.append(f"{o['id']} #{i} {v}" if v != "unverified" else f"{o['id']} #{i}")

    renderer = Renderer(assets, device)
    V = len(inst)
    per_call = max(1, cfg.batch_pixels // (cfg.width * cfg.height))
    images, hand_mask, obj_mask = [], [], []
    for s in range(0, V, per_call):
        e = min(V, s + per_call)
        vb = ViewBatch(cfg.width, cfg.height, np.tile(k_int, (e - s, 1)), np.stack(cams[s:e]), inst[s:e],
                       light_dir=np.stack(lights[s:e]), ambient=np.full(e - s, cfg.ambient), background=np.tile(BACKGROUND, (e - s, 1)))
        out = renderer.render(vb, require_visible=False)
        wp.synchronize_device(renderer.device)
        rgb = np.clip(out["rgb"].numpy() * 255.0 + 0.5, 0, 255).astype(np.uint8)
        hit = out["instance"].numpy()
        first = np.concatenate([[0], np.cumsum([len(x) for x in inst[s:e]])])[:-1]  # the object is each view's first instance
        local = hit - first[:, None, None]
        hand = (hit >= 0) & (local > 0)
        if cfg.outline:
            rgb[_edges(hand, hit)] //= 3
        images.extend(list(rgb))
        obj_mask.append((hit >= 0) & (local == 0))
        hand_mask.append(hand)
    return Snapshot(grasps_paths=gpaths, images=images, file=np.array(file_, np.int64), grasp=np.array(grasp_, np.int64),
                    view=np.array(view_, np.int64), verdict=verdicts, labels=labels, hand_mask=np.concatenate(hand_mask),
                    object_mask=np.concatenate(obj_mask), cam_pose=np.stack(cams), intrinsics=np.tile(k_int, (V, 1)))


def _edges(hand: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """(V, H, W) hand pixels with a 4-neighbour that is not the same hand link (the silhouette and
    the borders between links)."""
    pad = np.pad(hit, ((0, 0), (1, 1), (1, 1)), mode="edge")
    c = pad[:, 1:-1, 1:-1]
    other = (pad[:, :-2, 1:-1] != c) | (pad[:, 2:, 1:-1] != c) | (pad[:, 1:-1, :-2] != c) | (pad[:, 1:-1, 2:] != c)
    return hand & other


def snapshot_images(grasps_path, results_path=None, indices=None, views: int = 2, width: int = 320, height: int = 240,
                    device=None, config: SnapshotConfig | None = None) -> list:
    """(H, W, 3) uint8 RGB pictures: ``views`` per grasp, grasp by grasp (see :func:`snapshot`);
    ``config`` (a :class:`SnapshotConfig`) overrides ``views``, ``width`` and ``height``."""
    cfg = config or SnapshotConfig(views=views, width=width, height=height)
    return snapshot(grasps_path, results_path, indices, cfg, device).images


# ------------------------------------------------------------------------------------------ sheets
def contact_sheet(images: Sequence[np.ndarray], columns: int, labels: Sequence[str] | None = None,
                  background=BACKGROUND) -> np.ndarray:
    """The pictures (all (H, W, 3) uint8) tiled ``columns`` to a row, left to right then down, each
    with its label (if any) written in its top-left corner; empty tiles are ``background``."""
    import cv2

    if len(images) == 0:
        raise CordexError("contact sheet", "no pictures")
    shape = np.shape(images[0])
    if len(shape) != 3 or shape[2] != 3:
        raise CordexError("contact sheet picture 0", f"shape {shape}, need (H, W, 3)")
    for j, im in enumerate(images):
        if np.shape(im) != shape:
            raise CordexError(f"contact sheet picture {j}", f"shape {np.shape(im)} differs from picture 0's {shape}")
    if labels is not None and len(labels) != len(images):
        raise CordexError("contact sheet labels", f"{len(labels)} labels for {len(images)} pictures")
    if int(columns) < 1:
        raise CordexError(f"columns {columns}", "must be at least 1")
    H, W = shape[:2]
    cols = min(int(columns), len(images))
    rows = -(-len(images) // cols)
    sheet = np.empty((rows * H, cols * W, 3), np.uint8)
    sheet[:] = np.clip(np.asarray(background, np.float64) * 255 + 0.5, 0, 255).astype(np.uint8)
    scale = max(0.3, min(0.6, H / 600))
    for j, im in enumerate(images):
        r, c = divmod(j, cols)
        tile = np.ascontiguousarray(np.asarray(im, np.uint8))
        if labels is not None and labels[j]:
            org = (4, 4 + int(round(22 * scale)))
            cv2.putText(tile, str(labels[j]), org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 3, cv2.LINE_AA)
            cv2.putText(tile, str(labels[j]), org, cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20), 1, cv2.LINE_AA)
        sheet[r * H:(r + 1) * H, c * W:(c + 1) * W] = tile
        if c:  # a thin separator between tiles
            sheet[r * H:(r + 1) * H, c * W] = 200
        if r:
            sheet[r * H, c * W:(c + 1) * W] = 200
    return sheet


def write_png(path: str, image: np.ndarray):
    """Write an (H, W, 3) uint8 RGB picture as PNG atomically (a temporary name, then os.replace)."""
    import cv2

    check_output(path, "file", (".png",))
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(np.asarray(image, np.uint8)[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise CordexError(path, "PNG encoding failed")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_bytes_atomic(path, buf.tobytes())


def write_contact_sheet(grasps_path, out_png: str, results_path=None, indices=None, max_grasps: int | None = None,
                        config: SnapshotConfig | None = None, device=None, warn=_warn_stderr, **settings) -> dict:
    """Render grasps (``indices``, or the first / best ``max_grasps`` as ``config.pick`` says) and
    write their pictures as one labelled contact sheet PNG ``out_png`` (atomically). ``settings``
    are :class:`SnapshotConfig` fields (views=3, pick="best", ...). Returns a summary: the file,
    grasps, pictures, sheet size, verdict counts, seconds."""
    import time

    t = time.perf_counter()
    gpaths, rpaths = _paths(grasps_path, "grasp sets"), _paths(results_path, "--results")
    check_output(out_png, "file", (".png",), inputs=gpaths + rpaths)
    if config is not None and settings:
        raise CordexError("write_contact_sheet", "give either config or settings, not both")
    cfg = config or SnapshotConfig(**settings)
    if max_grasps is not None:
        from .config import check_field

        cfg = dataclasses.replace(cfg, max_grasps=check_field(SnapshotConfig, "max_grasps", max_grasps, "--max-grasps"))
    snap = snapshot(gpaths, rpaths or None, indices, cfg, device, limit=cfg.max_grasps, warn=warn)
    n = len(snap.images) // cfg.views
    # default: whole grasps to a row, as many as make the sheet about 16:9
    cols = cfg.columns or cfg.views * max(1, int(round(np.sqrt(16 / 9 * n * cfg.height / (cfg.width * cfg.views)))))
    sheet = contact_sheet(snap.images, cols, snap.labels)
    write_png(out_png, sheet)
    counts: dict = {}
    for v in snap.verdict[::cfg.views]:
        counts[v.split(",")[0]] = counts.get(v.split(",")[0], 0) + 1
    return {"out": out_png, "grasps": n, "pictures": len(snap.images), "views": cfg.views, "width": int(sheet.shape[1]),
            "height": int(sheet.shape[0]), "bytes": os.path.getsize(out_png), "verdicts": counts,
            "shown": [{"grasps": snap.grasps_paths[int(f)], "index": int(i)} for f, i in zip(snap.file[::cfg.views], snap.grasp[::cfg.views])],
            "seconds": round(time.perf_counter() - t, 3)}


__all__ = ["Azimuth", "Pick", "Snapshot", "SnapshotConfig", "VERDICT_COLORS", "contact_sheet", "link_meshes", "snapshot",
           "snapshot_images", "write_contact_sheet", "write_png"]
