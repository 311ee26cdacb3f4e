"""Human demonstrations: the demo folder format, its ingest (scale and fingertip contacts), and the
built-in demonstrations of the nine categories.

A **demo folder** (format "cordex-demo", version 1) holds what a phone video of a person holding
the object gives after reconstruction (e.g. VGGT for the scene, WiLoR for the hand):

==================  =========================================================================
``demo.json``       ``{"format": "cordex-demo", "version": 1, "category": "drill" (optional),
                    "keypoints": "tips5" | "mano21", "fingers": [fingers in contact, optional]}``
``frames.npz``      ``rgb`` (T, H, W, 3) uint8, ``mask`` (T, H, W) uint8 (object pixels > 0),
                    ``intrinsics`` (T, 4) fx, fy, cx, cy (pixels, OpenCV), ``cam_pose`` (T, 7)
                    camera-to-world in the reconstruction's frame (position at its unknown scale,
                    then w, x, y, z), optionally ``depth`` (T, H, W) float32 metres (0: none)
``object.npz``      ``points`` (P, 3) the object's point cloud in the reconstruction's frame (the
                    same unknown scale), optionally ``normals`` (P, 3)
``hand.npz``        ``keypoints`` (T, K, 3) metres, in each frame's camera frame: K = 5 fingertips
                    (thumb, index, middle, ring, little) or K = 21 MANO joints (tips 4, 8, 12, 16,
                    20); NaN where the tracker lost a joint
==================  =========================================================================

To convert a real recording: export the reconstruction's per-frame camera poses and intrinsics,
the object's points (segmented from the scene) and object masks, and the hand tracker's 3D
keypoints in each camera frame; write them as above.

**Ingest** (:func:`ingest`) recovers the reconstruction's scale as the paper does: fingertips
(metric, camera frames) placed in the reconstruction by each frame's camera, the scale chosen to
minimise the distance of each fingertip to its nearest object point (a log-scale search, then a
golden-section refinement). The fingertip contacts are the nearest object points to the
fingertips (median over frames), in the demo object's frame (the reconstruction's, scaled to
metres), with the frames in which each contact is visible (inside the mask, not behind the
surface: depth test against the frame's depth, else against the point cloud's own z-buffer).
It writes ``ingested.json`` (format "cordex-demo-contacts") into the folder.

**Built-in demos** (:func:`make_demo`, ``cordex demo make``): a reference object of the category,
contacts for all five fingertips authored on its parts (:data:`AUTHORED`: designated fingers on the
functional part, the others where a person holds the tool), frames along a hand-held camera
path, the point cloud at a wrong scale in a displaced frame, and fingertip noise of a few
millimetres. :func:`authored_contacts` applies the same authoring to any generated object of the
category: the ground truth for scoring transfer (``truth.json``), which ingest and transfer never read.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .config import setting, validate
from .errors import CordexError, read_versioned_json
from .hands.model import FINGERS
from .npz_io import atomic_savez, write_json_atomic

FORMAT, VERSION = "cordex-demo", 1
INGESTED_FORMAT, INGESTED_VERSION = "cordex-demo-contacts", 1
MANO_TIPS = {"thumb": 4, "index": 8, "middle": 12, "ring": 16, "little": 20}
DEMO_SEED = 9001  # the built-in demos' reference objects come from this seed: never an evaluation seed
TIP_OFFSET = 0.002  # m: a hand tracker's fingertip keypoint (the tip of the finger's skin) sits about this far off the surface it touches

# Where a person's five fingertips touch each category's tool: (part, point in the part's box in
# [-1, 1]^3 of the object frame, outward normal of the touched side). The designated fingers are
# on the functional part.
AUTHORED = {
    "drill": {"index": ("trigger", (0.6, 0, 0.1), (1, 0, 0)), "middle": ("handle", (1, 0, 0.05), (1, 0, 0)),
              "ring": ("handle", (1, 0, -0.3), (1, 0, 0)), "little": ("handle", (1, 0, -0.6), (1, 0, 0)),
              "thumb": ("handle", (0, 1, 0.55), (0, 1, 0))},
    "pipette": {"thumb": ("button", (0, 0, 1), (0, 0, 1)), "index": ("finger_hook", (0, 0, -1), (0, 0, -1)),
                "middle": ("body", (1, 0, 0.55), (1, 0, 0)), "ring": ("body", (1, 0, 0.2), (1, 0, 0)),
                "little": ("body", (1, 0, -0.15), (1, 0, 0))},
    "stapler": {"index": ("press_pad", (0.2, 0.35, 1), (0, 0, 1)), "middle": ("press_pad", (0.2, -0.35, 1), (0, 0, 1)),
                "ring": ("arm", (-0.2, -0.3, 1), (0, 0, 1)), "little": ("arm", (-0.5, -0.3, 1), (0, 0, 1)),
                "thumb": ("base", (0.3, 1, 0), (0, 1, 0))},
    "spray_bottle": {"index": ("trigger", (1, 0, 0.45), (1, 0, 0)), "middle": ("trigger", (1, 0, -0.45), (1, 0, 0)),
                     "ring": ("neck", (1, 0, -0.4), (1, 0, 0)), "little": ("bottle", (1, 0, 0.85), (1, 0, 0)),
                     "thumb": ("neck", (-1, 0, 0.2), (-1, 0, 0))},
    "hammer": {"index": ("grip", (1, 0, 0.45), (1, 0, 0)), "middle": ("grip", (1, 0, 0.05), (1, 0, 0)),
               "thumb": ("grip", (0, 1, 0.5), (0, 1, 0)), "ring": ("grip", (1, 0, -0.35), (1, 0, 0)),
               "little": ("grip", (1, 0, -0.7), (1, 0, 0))},
    "syringe": {"thumb": ("thumb_pad", (0, 0, 1), (0, 0, 1)), "index": ("flange", (0.75, 0, -1), (0, 0, -1)),
                "middle": ("flange", (-0.75, 0, -1), (0, 0, -1)), "ring": ("barrel", (0, 1, 0.4), (0, 1, 0)),
                "little": ("barrel", (0, 1, 0.0), (0, 1, 0))},
    "hair_dryer": {"index": ("switch", (1, 0, 0), (1, 0, 0)), "middle": ("handle", (1, 0, -0.15), (1, 0, 0)),
                   "ring": ("handle", (1, 0, -0.45), (1, 0, 0)), "little": ("handle", (1, 0, -0.75), (1, 0, 0)),
                   "thumb": ("handle", (0, 1, 0.5), (0, 1, 0))},
    "aerosol_can": {"index": ("actuator", (-0.2, 0, 1), (0, 0, 1)), "thumb": ("can", (0, 1, 0.7), (0, 1, 0)),
                    "middle": ("can", (1, 0, 0.75), (1, 0, 0)), "ring": ("can", (1, 0, 0.45), (1, 0, 0)),
                    "little": ("can", (1, 0, 0.15), (1, 0, 0))},
    "glue_gun": {"index": ("trigger", (1, 0, 0.45), (1, 0, 0)), "middle": ("trigger", (1, 0, -0.45), (1, 0, 0)),
                 "ring": ("handle", (1, 0, -0.4), (1, 0, 0)), "little": ("handle", (1, 0, -0.7), (1, 0, 0)),
                 "thumb": ("handle", (0, 1, 0.5), (0, 1, 0))},
}


def authored_contacts(asset) -> dict:
    """{finger: {"position", "normal", "part"}} of the authored contacts (:data:`AUTHORED`) on a
    generated object of its category: per finger, the surface sample of the named part, on its
    side facing the authored normal, nearest to the authored point of the part's box."""
    from .geometry import surface_samples

    rules = AUTHORED.get(asset.category)
    if rules is None:
        raise CordexError(f"category '{asset.category}'", "has no authored demonstration")
    if asset.face_part is None or not asset.part_names:
        raise CordexError(f"object '{asset.name}'", "has no part labels (authored contacts need a generated object)")
    out = {}
    for finger, (part, where, side) in rules.items():
        if part not in asset.part_names:
            raise CordexError(f"object '{asset.name}'", f"has no part '{part}'")
        mask = asset.face_part == asset.part_names.index(part)
        pts, nrm, _ = surface_samples(asset.vertices, asset.faces, 600, seed=7, oversample=4, face_mask=mask)
        lo, hi = pts.min(0), pts.max(0)
        target = 0.5 * (lo + hi) + 0.5 * (hi - lo) * np.asarray(where, float)
        facing = nrm @ np.asarray(side, float) > 0.5
        cand = np.nonzero(facing)[0] if facing.any() else np.arange(len(pts))
        i = cand[np.argmin(np.linalg.norm(pts[cand] - target, axis=1))]
        out[finger] = {"position": pts[i], "normal": nrm[i] / np.linalg.norm(nrm[i]), "part": part}
    return out


@dataclass(kw_only=True)
class DemoConfig:
    """The built-in demonstrations (``--set demo.KEY=VALUE``) and ingest."""

    SECTION: ClassVar[str] = "demo"
    frames: int = setting(12, min=2, max=240, help="frames along the hand-held camera path")
    size: int = setting(256, min=32, max=1024, help="frame width and height, pixels")
    tip_noise: float = setting(0.003, min=0, max=0.05, option="--noise", help="m: fingertip keypoint noise per frame")
    seed: int = setting(0, min=0, help="seed of the camera path, the reconstruction's frame and scale, the noise")
    contact_distance: float = setting(0.025, min=0.001, max=0.2, help="m: a fingertip this close to the object touches it (ingest)")

    def __post_init__(self):
        validate(self)


# ----------------------------------------------------------------------------------- demo files
@dataclass
class Demo:
    """A demo folder in memory (see the module docstring)."""

    folder: str
    meta: dict
    rgb: np.ndarray
    mask: np.ndarray
    intrinsics: np.ndarray
    cam_pose: np.ndarray  # (T, 7) reconstruction frame, unknown scale
    depth: np.ndarray | None
    points: np.ndarray  # (P, 3) reconstruction frame
    normals: np.ndarray | None
    tips: np.ndarray  # (T, 5, 3) metres, camera frames, FINGERS order (NaN: lost)

    @property
    def frames(self) -> int:
        return len(self.rgb)

    @staticmethod
    def load(folder: str) -> "Demo":
        if not os.path.isdir(folder):
            raise CordexError(folder, "not a demo folder (no such folder)")
        meta = read_versioned_json(os.path.join(folder, "demo.json"), FORMAT, VERSION, "demo description")
        fr = _load(folder, "frames.npz", ("rgb", "mask", "intrinsics", "cam_pose"), ("depth",))
        ob = _load(folder, "object.npz", ("points",), ("normals",))
        hd = _load(folder, "hand.npz", ("keypoints",), ())
        T = len(fr["rgb"])
        where = lambda f, k: f"{os.path.join(folder, f)} '{k}'"  # noqa: E731
        if fr["rgb"].ndim != 4 or fr["rgb"].shape[-1] != 3 or T == 0:
            raise CordexError(where("frames.npz", "rgb"), f"needs (T, H, W, 3) with T >= 1, got {fr['rgb'].shape}")
        H, W = fr["rgb"].shape[1:3]
        shapes = {"mask": (T, H, W), "intrinsics": (T, 4), "cam_pose": (T, 7)}
        if fr.get("depth") is not None:
            shapes["depth"] = (T, H, W)
        for k, shp in shapes.items():
            if fr[k].shape != shp:
                raise CordexError(where("frames.npz", k), f"needs shape {shp} (one per frame), got {fr[k].shape}")
        for k in ("intrinsics", "cam_pose") + (("depth",) if fr.get("depth") is not None else ()):
            if not np.all(np.isfinite(fr[k])):
                raise CordexError(where("frames.npz", k), "holds NaN or infinite values")
        if np.any(fr["intrinsics"][:, :2] <= 0):
            raise CordexError(where("frames.npz", "intrinsics"), "fx and fy must be positive")
        q = np.linalg.norm(fr["cam_pose"][:, 3:], axis=1)
        if np.any(q < 1e-6):
            raise CordexError(where("frames.npz", "cam_pose"), f"frame {int(np.argmin(q))} has a zero quaternion")
        pts = np.asarray(ob["points"], np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 10 or not np.all(np.isfinite(pts)):
            raise CordexError(where("object.npz", "points"), f"needs (P, 3) finite points, P >= 10, got {pts.shape}")
        nrm = ob.get("normals")
        if nrm is not None and nrm.shape != pts.shape:
            raise CordexError(where("object.npz", "normals"), f"needs shape {pts.shape}, got {nrm.shape}")
        kp = np.asarray(hd["keypoints"], np.float64)
        if kp.ndim != 3 or kp.shape[0] != T or kp.shape[2] != 3 or kp.shape[1] not in (5, 21):
            raise CordexError(where("hand.npz", "keypoints"), f"needs (T={T}, 5 or 21, 3), got {kp.shape}")
        tips = kp if kp.shape[1] == 5 else kp[:, [MANO_TIPS[f] for f in FINGERS]]
        if not np.isfinite(tips).any():
            raise CordexError(where("hand.npz", "keypoints"), "holds no finite fingertip")
        return Demo(folder, meta, fr["rgb"], fr["mask"], fr["intrinsics"].astype(np.float64), fr["cam_pose"].astype(np.float64),
                    None if fr.get("depth") is None else fr["depth"].astype(np.float32), pts,
                    None if nrm is None else np.asarray(nrm, np.float64), tips)


def _load(folder, name, keys, optional) -> dict:
    path = os.path.join(folder, name)
    if not os.path.isfile(path):
        raise CordexError(path, "missing from the demo folder")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise CordexError(path, f"lacks {', '.join(missing)}")
            return {k: z[k] for k in keys} | {k: (z[k] if k in z.files else None) for k in optional}
    except CordexError:
        raise
    except Exception as e:  # a truncated or foreign file
        raise CordexError(path, f"not a readable .npz ({str(e).splitlines()[0][:120]})") from None


# ----------------------------------------------------------------------------------- ingest
@dataclass
class IngestedDemo:
    """Contacts of a demo in its object's frame (the reconstruction's, in metres) and its frames'
    metric cameras: what transfer reads."""

    folder: str
    scale: float  # metres per reconstruction unit
    residual: float  # m: median fingertip-to-surface distance at the recovered scale
    contacts: dict  # finger -> {"position": (3,), "normal": (3,), "tip_distance": m, "frames": [t, ...]}
    cam_pose: np.ndarray  # (T, 7) metric
    category: str | None = None

    def to_json(self) -> dict:
        return {"format": INGESTED_FORMAT, "version": INGESTED_VERSION, "category": self.category, "scale": self.scale,
                "residual_m": self.residual, "frame": "demo object (the reconstruction's frame, in metres)",
                "cam_pose": self.cam_pose.tolist(),
                "contacts": {f: {"position": np.asarray(c["position"]).tolist(), "normal": np.asarray(c["normal"]).tolist(),
                                 "tip_distance_m": float(c["tip_distance"]), "frames": list(map(int, c["frames"]))}
                             for f, c in self.contacts.items()}}

    @staticmethod
    def load(folder: str) -> "IngestedDemo":
        path = os.path.join(folder, "ingested.json")
        if not os.path.isfile(path):
            raise CordexError(folder, "the demo is not ingested yet (no ingested.json): run `cordex demo ingest` first")
        d = read_versioned_json(path, INGESTED_FORMAT, INGESTED_VERSION, "ingested demo")
        try:
            contacts = {f: {"position": np.asarray(c["position"], float), "normal": np.asarray(c["normal"], float),
                            "tip_distance": float(c["tip_distance_m"]), "frames": list(c["frames"])} for f, c in d["contacts"].items()}
            return IngestedDemo(folder, float(d["scale"]), float(d["residual_m"]), contacts, np.asarray(d["cam_pose"], float),
                                d.get("category"))
        except (KeyError, TypeError, ValueError) as e:
            raise CordexError(path, f"malformed ingested demo ({e})") from None


def _tips_world(demo: Demo, scale: float) -> np.ndarray:
    """(T, 5, 3) fingertips in the metric reconstruction frame for a scale: R_t k + scale * c_t."""
    from .transforms import quat_to_mat

    R = quat_to_mat(demo.cam_pose[:, 3:] / np.linalg.norm(demo.cam_pose[:, 3:], axis=1, keepdims=True))
    return np.einsum("tij,tfj->tfi", R, demo.tips) + scale * demo.cam_pose[:, None, :3]


def recover_scale(demo: Demo, fingers: list[int], lo: float = 1e-3, hi: float = 1e3) -> tuple[float, float]:
    """(scale, residual): the scale minimising the median distance of the fingertips to their nearest
    object point (a search over log10 scale, then golden-section refinement)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(demo.points)

    def cost(log_s):
        s = 10.0 ** log_s
        X = _tips_world(demo, s)[:, fingers].reshape(-1, 3)
        X = X[np.all(np.isfinite(X), 1)]
        d, _ = tree.query(X / s)
        return float(np.median(d * s))

    grid = np.linspace(np.log10(lo), np.log10(hi), 241)
    k = int(np.argmin([cost(g) for g in grid]))
    a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    g = (np.sqrt(5) - 1) / 2
    x1, x2 = b - g * (b - a), a + g * (b - a)
    f1, f2 = cost(x1), cost(x2)
    for _ in range(60):
        if f1 < f2:
            b, x2, f2 = x2, x1, f1
            x1 = b - g * (b - a)
            f1 = cost(x1)
        else:
            a, x1, f1 = x1, x2, f2
            x2 = a + g * (b - a)
            f2 = cost(x2)
    s = 10.0 ** (0.5 * (a + b))
    return s, cost(np.log10(s))


def _visible_frames(demo: Demo, p: np.ndarray, cam: np.ndarray, scale: float, tol: float = 0.006) -> list[int]:
    """Frames in which the metric point ``p`` projects inside the object mask and in front of the surface."""
    from .transforms import quat_to_mat

    frames = []
    pts = demo.points * scale
    H, W = demo.mask.shape[1:]
    for t in range(demo.frames):
        k = demo.intrinsics[t]
        R = quat_to_mat(cam[t, 3:] / np.linalg.norm(cam[t, 3:]))
        pc = R.T @ (p - cam[t, :3])
        if pc[2] <= 1e-6:
            continue
        u, v = pc[0] / pc[2] * k[0] + k[2], pc[1] / pc[2] * k[1] + k[3]
        x, y = int(np.floor(u)), int(np.floor(v))
        if not (0 <= x < W and 0 <= y < H) or demo.mask[t, y, x] == 0:
            continue
        if demo.depth is not None and demo.depth[t, y, x] > 0:
            front = float(demo.depth[t, y, x])
        else:  # the point cloud's own z-buffer around the pixel
            qc = (pts - cam[t, :3]) @ R
            z = qc[:, 2]
            ok = z > 1e-6
            uu, vv = qc[ok, 0] / z[ok] * k[0] + k[2], qc[ok, 1] / z[ok] * k[1] + k[3]
            near = (np.abs(uu - u) < 3) & (np.abs(vv - v) < 3)
            front = float(z[ok][near].min()) if near.any() else pc[2]
        if pc[2] <= front + tol:
            frames.append(t)
    return frames


def ingest(folder: str, contact_distance: float = 0.025, write: bool = True) -> IngestedDemo:
    """Scale and fingertip contacts of a demo folder (see the module docstring); writes ``ingested.json``."""
    from scipy.spatial import cKDTree

    demo = Demo.load(folder)
    listed = demo.meta.get("fingers") or list(FINGERS)
    bad = [f for f in listed if f not in FINGERS]
    if bad:
        raise CordexError(os.path.join(folder, "demo.json"), f"unknown finger '{bad[0]}' (fingers: {', '.join(FINGERS)})")
    fi = [FINGERS.index(f) for f in listed if np.isfinite(demo.tips[:, FINGERS.index(f)]).any()]
    if not fi:
        raise CordexError(os.path.join(folder, "hand.npz"), "no listed finger has a tracked fingertip")
    scale, residual = recover_scale(demo, fi)
    size = scale * float(np.linalg.norm(demo.points.max(0) - demo.points.min(0)))
    if not np.isfinite(scale) or residual > max(contact_distance, 0.25 * size):
        raise CordexError(folder, f"the scale search did not converge (best: {scale:.4g} m per unit, fingertips a median "
                                  f"{1000 * residual:.0f} mm from the object): check that the keypoints are metric and in the "
                                  f"frames' camera frames")
    cam = demo.cam_pose.copy()
    cam[:, :3] *= scale
    pts = demo.points * scale
    tree = cKDTree(pts)
    X = _tips_world(demo, scale)
    normals = demo.normals
    contacts = {}
    for f in fi:
        tips = X[:, f][np.all(np.isfinite(X[:, f]), 1)]
        tip = np.median(tips, axis=0)
        d, j = tree.query(tip)
        if d > contact_distance:
            continue  # a finger that does not touch the object
        if normals is not None:
            n = normals[j] / max(np.linalg.norm(normals[j]), 1e-12)
        else:
            _, nb = tree.query(pts[j], k=min(16, len(pts)))
            c = pts[nb] - pts[nb].mean(0)
            n = np.linalg.svd(c, full_matrices=False)[2][-1]
        if n @ (tip - pts[j]) < 0:
            n = -n
        frames = _visible_frames(demo, pts[j], cam, scale)
        contacts[FINGERS[f]] = {"position": pts[j], "normal": n, "tip_distance": float(d), "frames": frames}
    if not contacts:
        raise CordexError(folder, f"no fingertip comes within {1000 * contact_distance:.0f} mm of the object")
    unseen = [f for f, c in contacts.items() if not c["frames"]]
    if len(unseen) == len(contacts):
        raise CordexError(folder, "no contact is visible in any frame (outside the masks or behind the surface)")
    out = IngestedDemo(folder, scale, residual, contacts, cam, demo.meta.get("category"))
    if write:
        write_json_atomic(os.path.join(folder, "ingested.json"), out.to_json())
    return out


# ----------------------------------------------------------------------------------- built-in demos
def make_demo(category: str, out: str, frames: int = 12, width: int = 256, height: int = 256, seed: int = 0,
              tip_noise: float = 0.003, device=None) -> dict:
    """Write the built-in demo of ``category`` to the folder ``out`` (see the module docstring)."""
    from .geometry import surface_samples
    from .objects import generate_object, resolve_category
    from .render import Renderer, ViewBatch, intrinsics_from_fov, look_at, rgb_uint8
    from .transforms import mat_to_quat, quat_to_mat
    from .warp_setup import init_warp

    category = resolve_category(category)
    device = init_warp(device)
    import zlib

    rng = np.random.default_rng([seed, DEMO_SEED, zlib.crc32(category.encode())])
    asset = generate_object(category, DEMO_SEED, 0)
    truth = authored_contacts(asset)
    radius = float(np.linalg.norm(asset.vertices, axis=1).max())
    # a hand-held camera: an arc around the front and both sides, at varying heights
    az = np.linspace(-2.2, 2.2, frames) + rng.normal(0, 0.05, frames)
    el = 0.5 * np.sin(np.linspace(0, 2 * np.pi, frames)) + 0.35  # from a little below to well above: tops show too
    dist = 2.4 * radius / np.tan(np.deg2rad(22.5)) * rng.uniform(0.95, 1.05, frames) / 2
    eyes = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], 1) * dist[:, None]
    look = rng.normal(0, 0.005, (frames, 3))
    K = np.tile(intrinsics_from_fov(width, height, 45.0), (frames, 1))
    cams = np.stack([look_at(e, t) for e, t in zip(eyes, look)])
    vb = ViewBatch(width, height, K, cams, [[(0, np.array([0, 0, 0, 1.0, 0, 0, 0]))] for _ in range(frames)])
    ld = rng.normal(size=(frames, 3))
    ld[:, 2] = np.abs(ld[:, 2]) + 0.5
    vb.light_dir = ld / np.linalg.norm(ld, axis=1, keepdims=True)
    vb.ambient = np.full(frames, 0.35)
    vb.background = rng.uniform(0.2, 0.8, (frames, 3))
    vb.background_noise = np.full(frames, 0.2)
    res = Renderer([asset], device).render(vb)
    # the reconstruction: another frame, another scale
    true_scale = float(10 ** rng.uniform(-0.7, 0.7))  # metres per reconstruction unit
    q0 = rng.normal(size=4)
    R0 = quat_to_mat(q0 / np.linalg.norm(q0))
    t0 = rng.uniform(-0.3, 0.3, 3)
    to_recon = lambda x: (x @ R0.T + t0) / true_scale  # noqa: E731
    pts, nrm, _ = surface_samples(asset.vertices, asset.faces, 4000, seed=seed + 1)
    cam_recon = np.concatenate([to_recon(cams[:, :3]), mat_to_quat(R0 @ quat_to_mat(cams[:, 3:]))], 1)
    # fingertips: contact + a pad's radius along the normal, noisy per frame, in each camera frame
    tips_w = np.stack([truth[f]["position"] + TIP_OFFSET * truth[f]["normal"] for f in FINGERS])
    Rc = quat_to_mat(cams[:, 3:])
    noisy = tips_w[None] + rng.normal(0, tip_noise, (frames, 5, 3)) + rng.normal(0, tip_noise / 2, (1, 5, 3))
    tips_c = np.einsum("tji,tfj->tfi", Rc, noisy - cams[:, None, :3])
    os.makedirs(out, exist_ok=True)
    atomic_savez(os.path.join(out, "frames.npz"), compressed=True,
                 rgb=rgb_uint8(res["rgb"]), mask=(res["mask"].numpy() > 0).astype(np.uint8),
                 intrinsics=K, cam_pose=cam_recon, depth=res["depth"].numpy().astype(np.float32))
    atomic_savez(os.path.join(out, "object.npz"), points=to_recon(pts).astype(np.float32), normals=(nrm @ R0.T).astype(np.float32))
    atomic_savez(os.path.join(out, "hand.npz"), keypoints=tips_c.astype(np.float32))
    write_json_atomic(os.path.join(out, "demo.json"), {"format": FORMAT, "version": VERSION, "category": category,
                                                       "keypoints": "tips5", "fingers": list(FINGERS), "builtin": True})
    write_json_atomic(os.path.join(out, "truth.json"), {
        "format": "cordex-demo-truth", "version": 1, "category": category, "object": asset.name, "seed": DEMO_SEED,
        "scale": true_scale, "to_reconstruction": {"rotation": R0.tolist(), "translation": t0.tolist()},
        "note": "scoring only: ingest and transfer never read this file",
        "contacts": {f: {"part": c["part"], "position_object": c["position"].tolist(),
                         "position_demo": (c["position"] @ R0.T + t0).tolist()} for f, c in truth.items()}})
    return {"out": out, "category": category, "object": asset.name, "frames": frames, "scale": true_scale,
            "fingers": list(truth)}


def demo_shard(ctx, shard, settings) -> dict:
    """Shard function of a run's demos stage: one category's built-in demo, made and ingested."""
    cfg = DemoConfig(**settings["demo"])
    folder = ctx.path(shard.args["out"])
    s = make_demo(shard.args["category"], folder, frames=cfg.frames, width=cfg.size, height=cfg.size, seed=cfg.seed,
                  tip_noise=cfg.tip_noise, device=ctx.device)
    d = ingest(folder, cfg.contact_distance)
    return {**s, "out": shard.args["out"], "recovered_scale": d.scale, "residual_mm": round(1000 * d.residual, 2),
            "contacts": sorted(d.contacts)}


DEMO_OUTPUTS = ("demo.json", "frames.npz", "object.npz", "hand.npz", "truth.json", "ingested.json")


def demos_job(cfg: DemoConfig, categories, folder_of):
    from .config import to_dict
    from .jobs import Shard, StageJob

    return StageJob(name="demos", settings={"demo": to_dict(cfg)}, defaults={"demo": to_dict(DemoConfig())}, unit="demos",
                    fn=demo_shard, shards=tuple(
        Shard(key=c, args={"category": c, "out": folder_of(c)}, outputs=tuple(os.path.join(folder_of(c), f) for f in DEMO_OUTPUTS),
              gpu=1 / 16) for c in categories))


__all__ = ["AUTHORED", "Demo", "DemoConfig", "demos_job", "IngestedDemo", "authored_contacts", "ingest", "make_demo", "recover_scale", "DEMO_SEED"]
