"""RGB-D rendering of object assets by Warp ray casting (the "Render" stage).

Camera convention: OpenCV pinhole, intrinsics (fx, fy, cx, cy) in pixels, camera frame x right,
y down, z forward; a camera pose maps camera to world as a position and a (w, x, y, z)
quaternion. Depth is metric z-depth, 0 where no surface is hit.

:class:`Renderer` holds the meshes on a device; :meth:`Renderer.render` renders a
:class:`ViewBatch` (any number of views, each seeing any number of object instances) in one
launch. :func:`sphere_views` gives views around one object (transfer); :func:`cube_views` the
training set-up (an object at a random pose in a 1 m cube, a random camera looking at it).
:func:`render_dataset` writes a resumable dataset of NumPy shards (format below).
"""

from __future__ import annotations

import hashlib
import os
import time
import zipfile
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import warp as wp

from .config import Choice, setting, validate
from .errors import CordexError
from .geometry import object_mesh
from .kernels.raycast import _backproject, _depth_noise, _raycast, _sample_valid
from .npz_io import atomic_savez
from .transforms import mat_to_quat, wxyz_to_xyzw

DATASET_FORMAT, DATASET_VERSION = "cordex-renders", 2  # 2: shards of one object each, keyed by object id


@dataclass
class DepthNoise:
    """Depth sensor noise; ``preset("none" | "stereo" | "tof")`` gives documented defaults."""

    sigma0: float = 0.0005  # m, constant part of the Gaussian noise
    sigma_z2: float = 0.0015  # 1/m, grows with z^2 (stereo-like)
    baseline: float = 0.05  # m, for disparity quantisation (0: none)
    subpixel: float = 8.0  # disparity steps per pixel
    grazing_cos: float = 0.15  # drop pixels whose |cos(ray, normal)| is below this
    edge_jump: float = 0.01  # m, a neighbour further than this in depth makes an edge pixel
    edge_drop: float = 0.5  # probability of dropping an edge pixel
    missing: float = 0.002  # probability of dropping any pixel

    @staticmethod
    def preset(name: str) -> "DepthNoise | None":
        if name == "none":
            return None
        if name == "stereo":
            return DepthNoise()
        if name == "tof":
            return DepthNoise(sigma0=0.001, sigma_z2=0.002, baseline=0.0, subpixel=0.0, grazing_cos=0.1, edge_jump=0.01,
                              edge_drop=0.8, missing=0.001)
        raise CordexError(f"--noise {name}", "choose none, stereo or tof")


@dataclass
class ViewBatch:
    """V views of one image size. ``instances[v]`` lists (object index, pose 7: pos + wxyz)."""

    width: int
    height: int
    intrinsics: np.ndarray  # (V, 4) fx, fy, cx, cy
    cam_pose: np.ndarray  # (V, 7) camera-to-world, position + (w, x, y, z)
    instances: list
    light_dir: np.ndarray = None  # (V, 3) unit, towards the light, world frame
    ambient: np.ndarray = None  # (V,)
    background: np.ndarray = None  # (V, 3)
    background_noise: np.ndarray = None  # (V,)

    def __post_init__(self):
        V = len(self.intrinsics)
        if self.width <= 0 or self.height <= 0:
            raise CordexError(f"image size {self.width}x{self.height}", "width and height must be positive")
        k = np.asarray(self.intrinsics, np.float64).reshape(V, 4)
        if not np.all(np.isfinite(k)) or np.any(k[:, :2] <= 0):
            bad = int(np.nonzero(~np.all(np.isfinite(k), 1) | np.any(k[:, :2] <= 0, 1))[0][0])
            raise CordexError(f"view {bad} intrinsics {k[bad].tolist()}", "fx and fy must be positive and finite")
        self.intrinsics = k
        self.cam_pose = np.asarray(self.cam_pose, np.float64).reshape(V, 7)
        if len(self.instances) != V:
            raise CordexError("views", "one instance list per view needed")
        self.light_dir = np.tile([0.3, -0.4, 0.87], (V, 1)) if self.light_dir is None else np.asarray(self.light_dir, float)
        self.light_dir = self.light_dir / np.linalg.norm(self.light_dir, axis=1, keepdims=True)
        self.ambient = np.full(V, 0.35) if self.ambient is None else np.asarray(self.ambient, float)
        self.background = np.full((V, 3), 0.5) if self.background is None else np.asarray(self.background, float)
        self.background_noise = np.zeros(V) if self.background_noise is None else np.asarray(self.background_noise, float)

    def __len__(self):
        return len(self.intrinsics)


def intrinsics_from_fov(width: int, height: int, fov_y_deg: float) -> np.ndarray:
    fy = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2)
    return np.array([fy, fy, width / 2.0, height / 2.0])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose (7: pos + wxyz) of an OpenCV camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(x, np.float64) for x in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    if abs(np.dot(z, up)) > 0.999:
        up = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(z, up)  # image right; y = z x x points down in the image
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.concatenate([eye, mat_to_quat(np.stack([x, y, z], axis=1))])


def fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def sphere_views(asset_index: int, radius: float, n: int, width=256, height=256, fov_y_deg=45.0, rng=None) -> ViewBatch:
    """``n`` views of an object at the origin from viewpoints spread uniformly on a sphere."""
    eyes = fibonacci_sphere(n) * radius
    k = np.tile(intrinsics_from_fov(width, height, fov_y_deg), (n, 1))
    inst = [[(asset_index, np.array([0, 0, 0, 1.0, 0, 0, 0]))] for _ in range(n)]
    return _lit(ViewBatch(width, height, k, np.stack([look_at(e, np.zeros(3)) for e in eyes]), inst), rng)


def cube_views(asset_indices, n: int, rng: np.random.Generator, width=256, height=256, fov_y_deg=45.0,
               distance=(0.6, 1.2), objects=None) -> ViewBatch:
    """The paper's training set-up: per view an object at a random pose inside a 1 m cube
    (centred at the origin), seen from a random camera at ``distance`` (metres, range) looking at
    the object. The object of each view is drawn from ``asset_indices``, or is ``objects[i]``."""
    poses, eyes, objs = [], [], []
    for i in range(n):
        o = int(rng.choice(asset_indices)) if objects is None else int(objects[i])
        q = rng.normal(size=4)
        pos = rng.uniform(-0.4, 0.4, 3)
        poses.append(np.concatenate([pos, q / np.linalg.norm(q)]))
        d = rng.normal(size=3)
        eyes.append(pos + d / np.linalg.norm(d) * rng.uniform(*distance))
        objs.append(o)
    k = np.tile(intrinsics_from_fov(width, height, fov_y_deg), (n, 1))
    cams = np.stack([look_at(e, p[:3]) for e, p in zip(eyes, poses)])
    return _lit(ViewBatch(width, height, k, cams, [[(o, p)] for o, p in zip(objs, poses)]), rng)


def _lit(vb: ViewBatch, rng) -> ViewBatch:
    """Randomised lights and backgrounds (solid or noisy), when ``rng`` is given."""
    if rng is None:
        return vb
    V = len(vb)
    d = rng.normal(size=(V, 3))
    d[:, 2] = np.abs(d[:, 2])
    vb.light_dir = d / np.linalg.norm(d, axis=1, keepdims=True)
    vb.ambient = rng.uniform(0.2, 0.5, V)
    vb.background = rng.uniform(0.0, 1.0, (V, 3))
    vb.background_noise = np.where(rng.random(V) < 0.5, 0.0, rng.uniform(0.1, 0.6, V))
    return vb


class Renderer:
    """Meshes of one or more object assets on a device, with face colours and region labels."""

    def __init__(self, assets, device=None):
        if not assets:
            raise CordexError("render", "no objects")
        self.device = wp.get_device(device)
        self.assets = list(assets)
        self.meshes, offsets, colors, labels, bounds = [], [0], [], [], []
        for a in self.assets:
            if a.vertices is None or len(a.vertices) == 0 or len(a.faces) == 0:
                raise CordexError(f"object '{a.name}'", "empty mesh: nothing to render")
            self.meshes.append(object_mesh(a, self.device))
            c = 0.5 * (a.vertices.min(0) + a.vertices.max(0))
            bounds.append([*c, float(np.linalg.norm(a.vertices - c, axis=1).max()) * 1.0001 + 1e-6])
            lab = np.zeros(len(a.faces), np.int32)
            lab[a.region_mask("functional")] = 1
            lab[a.region_mask("avoid")] = 2
            labels.append(lab)
            colors.append(np.asarray(a.face_colors, np.float32))
            offsets.append(offsets[-1] + len(a.faces))
        dev = self.device
        self.mesh_ids = wp.array(np.array([m.id for m in self.meshes], np.uint64), dtype=wp.uint64, device=dev)
        self.face_offset = wp.array(np.array(offsets[:-1], np.int32), dtype=wp.int32, device=dev)
        self.face_color = wp.array(np.concatenate(colors), dtype=wp.vec3, device=dev)
        self.face_label = wp.array(np.concatenate(labels), dtype=wp.int32, device=dev)
        self.mesh_bound = wp.array(np.array(bounds, np.float32), dtype=wp.vec4, device=dev)  # bounding spheres

    def _device_views(self, views: ViewBatch) -> dict:
        """The views' cameras, lights and instance tables on this device (cached on the batch)."""
        cache = getattr(views, "_device_cache", None)
        if cache is not None and cache[0] is self:
            return cache[1]
        counts = np.array([len(lst) for lst in views.instances])
        if counts.sum() == 0:
            raise CordexError("views", "no object instances to render")
        flat = [item for lst in views.instances for item in lst]
        obj = np.array([int(o) for o, _ in flat])
        bad = np.nonzero((obj < 0) | (obj >= len(self.assets)))[0]
        if len(bad):
            v = int(np.searchsorted(np.cumsum(counts), bad[0], side="right"))
            raise CordexError(f"view {v}", f"object index {obj[bad[0]]} out of range")
        pose = np.array([np.asarray(p, np.float64) for _, p in flat]).reshape(-1, 7)
        q = pose[:, 3:7] / np.linalg.norm(pose[:, 3:7], axis=1, keepdims=True)
        cq = views.cam_pose[:, 3:7] / np.linalg.norm(views.cam_pose[:, 3:7], axis=1, keepdims=True)
        f32, dev = np.float32, self.device
        arr = lambda x, t: wp.array(np.asarray(x, np.int32 if t is wp.int32 else f32), dtype=t, device=dev)  # noqa: E731
        d = {"inst_mesh": arr(obj, wp.int32), "inst_pose": arr(np.concatenate([pose[:, :3], wxyz_to_xyzw(q)], 1), wp.transform),
             "start": arr(np.concatenate([[0], np.cumsum(counts)]), wp.int32),
             "cam_pose": arr(np.concatenate([views.cam_pose[:, :3], wxyz_to_xyzw(cq)], 1), wp.transform),
             "intrinsics": arr(views.intrinsics, wp.vec4), "light_dir": arr(views.light_dir, wp.vec3),
             "ambient": arr(views.ambient, float), "background": arr(views.background, wp.vec3),
             "background_noise": arr(views.background_noise, float)}
        views._device_cache = (self, d)
        return d

    def render(self, views: ViewBatch, noise: DepthNoise | None = None, seed: int = 0, max_depth: float = 100.0,
               require_visible: bool = True, out: dict | None = None) -> dict:
        """Render every view; returns Warp arrays (use ``wp.to_torch`` for zero-copy torch tensors,
        or ``.numpy()``): depth, depth_clean (noise-free), rgb, normal, mask, instance, obj_coords.

        The views' device tables are cached on the ViewBatch; pass a previous result as ``out``
        to render into its buffers again (no allocation)."""
        V, H, W = len(views), views.height, views.width
        dev = self.device
        d = self._device_views(views)
        if out is None or out["depth"].shape != (V, H, W):
            out = {
                "depth": wp.zeros((V, H, W), dtype=float, device=dev),
                "rgb": wp.zeros((V, H, W), dtype=wp.vec3, device=dev),
                "normal": wp.zeros((V, H, W), dtype=wp.vec3, device=dev),
                "mask": wp.zeros((V, H, W), dtype=wp.int32, device=dev),
                "instance": wp.zeros((V, H, W), dtype=wp.int32, device=dev),
                "obj_coords": wp.zeros((V, H, W), dtype=wp.vec3, device=dev),
            }
        intr, cam_w = d["intrinsics"], d["cam_pose"]
        wp.launch(_raycast, dim=(V, H, W), inputs=[
            self.mesh_ids, self.face_offset, self.face_color, self.face_label, self.mesh_bound, d["inst_mesh"], d["inst_pose"],
            d["start"], cam_w, intr, d["light_dir"], d["ambient"], d["background"], d["background_noise"], int(seed), float(max_depth)],
            outputs=[out["depth"], out["rgb"], out["normal"], out["mask"], out["instance"], out["obj_coords"]], device=dev)
        out["depth_clean"] = out["depth"]
        if noise is not None:
            noisy = wp.zeros_like(out["depth"])
            n = noise
            wp.launch(_depth_noise, dim=(V, H, W), inputs=[intr, n.sigma0, n.sigma_z2, n.baseline, n.subpixel, n.grazing_cos,
                                                           n.edge_jump, n.edge_drop, n.missing, int(seed) + 1, out["depth"], out["normal"]],
                      outputs=[noisy], device=dev)
            out["depth"] = noisy
        out["_intrinsics"], out["_cam_pose"] = intr, cam_w
        if require_visible:
            hits = (out["mask"].numpy() > 0).reshape(V, -1).sum(1)
            if (hits == 0).any():
                raise CordexError(f"view {int(np.nonzero(hits == 0)[0][0])}", "no object is in view (every pixel is background)")
        return out

    def backproject(self, out: dict) -> tuple:
        """Points (V, H, W, 3) in the camera and world frames from ``out['depth']`` (0 where no depth)."""
        d = out["depth"]
        pc = wp.zeros(d.shape, dtype=wp.vec3, device=self.device)
        pw = wp.zeros(d.shape, dtype=wp.vec3, device=self.device)
        wp.launch(_backproject, dim=d.shape, inputs=[out["_cam_pose"], out["_intrinsics"], d], outputs=[pc, pw], device=self.device)
        return pc, pw

    def sample_pixels(self, out: dict, count: int, seed: int = 0, min_mask: int = 1, method: str = "random",
                      points=None) -> wp.array:
        """Flat pixel indices (V, count) int32 (``y * W + x``) of ``count`` valid pixels per view
        (depth > 0, mask >= ``min_mask``), chosen on the device as :meth:`sample_points` does (-1
        where ``random`` found none); ``fps`` measures distances between ``points`` (V, H, W) vec3
        (the camera-frame back-projection when not given)."""
        from .kernels.raycast import farthest_pixels

        if method not in ("random", "fps"):
            raise CordexError(f"sampling method '{method}'", "choose random or fps")
        V = out["depth"].shape[0]
        idx = wp.zeros((V, count), dtype=wp.int32, device=self.device)
        wp.launch(_sample_valid, dim=(V, count if method == "random" else 1),
                  inputs=[int(seed), 256, out["depth"], out["mask"], int(min_mask)], outputs=[idx], device=self.device)
        if method == "fps":
            src = self.backproject(out)[0] if points is None else points
            start = wp.clone(idx)
            farthest_pixels(src, out["depth"], out["mask"], min_mask, start, count, idx)
        return idx

    def sample_points(self, out: dict, count: int, seed: int = 0, min_mask: int = 1, frame: str = "camera",
                      method: str = "random") -> np.ndarray:
        """``count`` valid pixels per view chosen on device, as points (V, count, 3): ``random``
        (rejection sampling; NaN where a view has fewer valid pixels than tries found) or ``fps``
        (farthest-point sampling from a random valid pixel; a view with fewer valid pixels than
        ``count`` repeats points, one without any gets NaN)."""
        pc, pw = self.backproject(out)
        src = pc if frame == "camera" else pw
        i = self.sample_pixels(out, count, seed, min_mask, method, points=src).numpy()
        pts = src.numpy().reshape(len(i), -1, 3)
        res = np.take_along_axis(pts, np.maximum(i, 0)[..., None], axis=1)
        res[i < 0] = np.nan
        return res


def rgb_uint8(rgb) -> np.ndarray:
    """8-bit colours (..., 3) uint8 of the renderer's float RGB in [0, 1] (a Warp array or NumPy), rounded."""
    rgb = rgb.numpy() if hasattr(rgb, "numpy") else np.asarray(rgb)
    return np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)


def project(points_cam: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) of camera-frame points (OpenCV convention, pixel centres at +0.5)."""
    fx, fy, cx, cy = (intrinsics[..., i, None] for i in range(4))
    return np.stack([points_cam[..., 0] / points_cam[..., 2] * fx + cx, points_cam[..., 1] / points_cam[..., 2] * fy + cy], -1)


# ----------------------------------------------------------------------------------- dataset
class ViewMode(Choice):
    SPHERE = "sphere"  # viewpoints spread on a sphere around each object
    CUBE = "cube"  # the object at a random pose in a 1 m cube, a random camera looking at it (the paper's set-up)


class NoiseModel(Choice):
    NONE = "none"
    STEREO = "stereo"
    TOF = "tof"


class Sampling(Choice):
    RANDOM = "random"
    FPS = "fps"


@dataclass(kw_only=True)
class RenderConfig:
    """Settings of the Render stage (``--set render.KEY=VALUE``)."""

    SECTION: ClassVar[str] = "render"
    views: int = setting(4, min=1, max=1_000_000, help="views per object")
    width: int = setting(256, min=8, max=4096, help="image width, pixels")
    height: int = setting(256, min=8, max=4096, help="image height, pixels")
    fov_deg: float = setting(45.0, min=1.0, max=170.0, option="--fov", help="vertical field of view, degrees")
    mode: ViewMode = setting(ViewMode.CUBE, choices=ViewMode,
                             help="cube: the object at a random pose in a 1 m cube (training); sphere: views around it")
    noise: NoiseModel = setting(NoiseModel.STEREO, choices=NoiseModel, help="depth noise model")
    points: int = setting(4096, min=1, max=65536, help="object points sampled per view")
    sampling: Sampling = setting(Sampling.RANDOM, choices=Sampling, help="how points are picked from the object pixels")
    shard_size: int = setting(64, min=1, max=4096, help="views per shard file")
    seed: int = setting(0, min=0, help="random seed of poses, lights, noise and point samples")

    def __post_init__(self):
        validate(self)


def _object_seed(object_id: str) -> int:
    return int(hashlib.sha256(object_id.encode()).hexdigest()[:8], 16)


def render_job(cfg: RenderConfig, objects: list[dict], folder: str = "") -> "StageJob":  # noqa: F821
    """The Render stage's job: per object (``id``, ``object``: relative path) its views in shards of
    ``shard_size``, written to ``<folder>/<id>/views_NNNNN.npz``. Cameras, poses and lights depend
    only on (seed, object id, view index), so objects can be added to a dataset; depth noise and
    point samples are drawn per shard, from (seed, object id, first view)."""
    from .config import to_dict
    from .jobs import Shard, StageJob

    shards = []
    for o in objects:
        for c in range(0, cfg.views, cfg.shard_size):
            n = min(cfg.shard_size, cfg.views - c)
            out = os.path.join(folder, o["id"], f"views_{c // cfg.shard_size:05d}.npz")
            shards.append(Shard(key=f"{o['id']}/{c // cfg.shard_size:05d}",
                                args={"object": o["object"], "object_id": o["id"], "first_view": c, "views": n, "output": out},
                                inputs=(o["object"],), outputs=(out,), size=n, gpu=1.0))
    return StageJob(name="render", settings={"render": to_dict(cfg)}, shards=tuple(shards), fn=render_shard, unit="views",
                    defaults={"render": to_dict(RenderConfig())})


def render_shard(ctx, shard, settings) -> dict:
    """Shard function of the Render stage: views ``first_view .. first_view + views`` of one object."""
    from .config import from_dict
    from .scenes.object_usd import read_object_usd
    from .warp_setup import init_warp

    a = shard.args
    cfg = from_dict(RenderConfig, settings["render"], "render settings")
    device = init_warp(ctx.device)
    asset = read_object_usd(ctx.path(a["object"]))
    if asset.name != a["object_id"]:
        raise CordexError(ctx.path(a["object"]), f"holds object '{asset.name}', not '{a['object_id']}'")
    renderer = Renderer([asset], device)
    oseed = _object_seed(a["object_id"])
    views = _views(cfg, asset, oseed, a["first_view"], a["first_view"] + a["views"])
    t = time.perf_counter()
    noise_seed, point_seed = (int(x) % (2 ** 31) for x in np.random.SeedSequence([cfg.seed, oseed, a["first_view"]]).generate_state(2))
    res = renderer.render(views, DepthNoise.preset(cfg.noise.value), seed=noise_seed)
    pts = renderer.sample_points(res, cfg.points, seed=point_seed, method=cfg.sampling.value)
    wp.synchronize_device(renderer.device)
    seconds = time.perf_counter() - t
    n = a["views"]
    atomic_savez(ctx.path(a["output"]), compressed=True,
                 depth=res["depth"].numpy().astype(np.float32), depth_clean=res["depth_clean"].numpy().astype(np.float32),
                 rgb=rgb_uint8(res["rgb"]), mask=res["mask"].numpy().astype(np.uint8),
                 normal=res["normal"].numpy().astype(np.float16), intrinsics=views.intrinsics.astype(np.float64),
                 cam_pose=views.cam_pose.astype(np.float64), object_pose=np.array([i[0][1] for i in views.instances], np.float64),
                 points=pts.astype(np.float32), view_index=np.arange(a["first_view"], a["first_view"] + n, dtype=np.int32),
                 object_id=np.array([a["object_id"]] * n))
    return {"object": a["object_id"], "views": n, "render_seconds": round(seconds, 4)}


def _views(cfg: RenderConfig, asset, object_seed: int, v0: int, v1: int) -> ViewBatch:
    """Views v0..v1 of one object (instance 0); each depends only on (seed, object, view index)."""
    parts = []
    for j in range(v0, v1):
        rng = np.random.default_rng([cfg.seed, object_seed, j])
        if cfg.mode == ViewMode.SPHERE:
            r = 2.2 * float(np.linalg.norm(asset.vertices, axis=1).max()) / np.tan(np.deg2rad(cfg.fov_deg) / 2) / 2
            eye = fibonacci_sphere(cfg.views)[j] * max(r, 0.15)
            vb = ViewBatch(cfg.width, cfg.height, intrinsics_from_fov(cfg.width, cfg.height, cfg.fov_deg)[None],
                           look_at(eye, np.zeros(3))[None], [[(0, np.array([0, 0, 0, 1.0, 0, 0, 0]))]])
            parts.append(_lit(vb, rng))
        else:
            parts.append(cube_views([0], 1, rng, cfg.width, cfg.height, cfg.fov_deg))
    return ViewBatch(cfg.width, cfg.height, np.concatenate([p.intrinsics for p in parts]), np.concatenate([p.cam_pose for p in parts]),
                     [p.instances[0] for p in parts], np.concatenate([p.light_dir for p in parts]),
                     np.concatenate([p.ambient for p in parts]), np.concatenate([p.background for p in parts]),
                     np.concatenate([p.background_noise for p in parts]))


def write_dataset_manifest(folder: str, cfg: RenderConfig, job, objects: list[dict], root: str | None = None):
    """``folder/manifest.json``: the index of a finished render dataset (format in :func:`render_dataset`);
    the job's paths are relative to ``root`` (default: ``folder``); the manifest's are relative to ``folder``."""
    from .config import to_dict
    from .npz_io import write_json_atomic

    root = root or folder
    rel = lambda p: os.path.relpath(os.path.join(root, p), folder)  # noqa: E731
    write_json_atomic(os.path.join(folder, "manifest.json"), {
        "format": DATASET_FORMAT, "version": DATASET_VERSION, "render": to_dict(cfg),
        "objects": [{"id": o["id"], "path": rel(o["object"])} for o in objects],
        "shards": [{"file": rel(s.args["output"]), "object_id": s.args["object_id"], "first_view": s.args["first_view"],
                    "views": s.args["views"]} for s in job.shards]})


def render_dataset(objects: list[str], out: str, config: RenderConfig | None = None, device=None, progress=None,
                   executor=None, restart: bool = False) -> dict:
    """Render ``config.views`` views of every object (USD paths) into the dataset folder ``out``.

    Layout: ``out/manifest.json`` (format "cordex-renders", version 2: the render settings, the
    objects by id with their paths, and every shard: file, object id, first view, views) and
    ``out/<object id>/views_NNNNN.npz`` with, for V views of that object: ``depth`` (V, H, W)
    float32 metres (noisy if noise is on), ``depth_clean``, ``rgb`` (V, H, W, 3) uint8, ``mask``
    (V, H, W) uint8 (0 background, 1 object, 2 functional, 3 avoid), ``normal`` (V, H, W, 3) float16
    camera frame, ``intrinsics`` (V, 4), ``cam_pose`` (V, 7) camera-to-world (pos + wxyz),
    ``object_pose`` (V, 7) object-to-world, ``points`` (V, P, 3) float32 camera-frame samples of the
    object pixels (NaN where missing), ``view_index`` (V,) and ``object_id`` (V,) str.
    The job's record (``out/job.json``) keeps every shard with its hashes; a killed run resumes
    where it stopped, a run with other settings is refused unless ``restart``. Read it with
    :class:`RenderDataset` (NumPy) or :class:`cordex_warp.training.data.RenderViews` (torch).
    """
    from .jobs import Ledger, removed_if_nothing_done, run_stage
    from .scenes.object_usd import read_object_usd
    from .warp_setup import init_warp

    cfg = config or RenderConfig()
    if os.path.isfile(out):
        raise CordexError(out, "is a file; a render dataset is a folder")
    for p in objects:
        if not os.path.isfile(p):
            raise CordexError(p, "no such file")
    device = init_warp(device)
    ids = [read_object_usd(p).name for p in objects]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise CordexError("--object", f"object '{dup[0]}' is given twice")
    led = Ledger.read(out, "job.json", "cordex-render-job", 1, "render job")
    with removed_if_nothing_done(led), led.lock():
        if restart:
            led.forget("render")
        objs = [{"id": i, "object": os.path.relpath(os.path.abspath(p), led.root)} for i, p in zip(ids, objects)]
        job = render_job(cfg, objs)
        res = run_stage(led, job, executor, device, progress, redo_hint="rerun with --restart, or pick another --out")
        write_dataset_manifest(led.root, cfg, job, objs)
    rendered = res.items_run
    secs = sum(res.summaries[k].get("render_seconds", 0.0) for k in res.ran_keys)
    return {"views": int(sum(s.size for s in job.shards)), "rendered": rendered, "kept": int(sum(s.size for s in job.shards)) - rendered,
            "out": out, "shards": len(job.shards), "images_per_s": round(rendered / secs, 2) if secs > 0 else None,
            "device": str(device), "noise": cfg.noise.value, "mode": cfg.mode.value}


class RenderDataset:
    """A render dataset read with NumPy: ``len`` views, ``view(i)`` one view's arrays, ``shard(k)`` a
    shard's; ``object_ids`` and ``views_of(id)``. ``path`` is a dataset folder or a run directory."""

    def __init__(self, path: str):
        folder = path
        if os.path.isfile(os.path.join(path, "run.json")):
            folder = os.path.join(path, "renders")
        man = os.path.join(folder, "manifest.json")
        if not os.path.isfile(man):
            raise CordexError(path, "no render dataset here (manifest.json missing: render it first)")
        from .jobs import read_manifest

        d = read_manifest(man, DATASET_FORMAT, DATASET_VERSION, "render dataset", mappings=("settings",))
        if int(d.get("version", 0)) < 2:
            raise CordexError(man, "a version 1 render dataset (shards by list order): render it again")
        self.folder, self.meta = folder, d
        self.shards = d.get("shards", [])
        ok = isinstance(self.shards, list) and all(isinstance(s, dict) and isinstance(s.get("file"), str) and
                                                   isinstance(s.get("views"), int) and s["views"] >= 0 and "object_id" in s
                                                   for s in self.shards)
        if not ok or not isinstance(d.get("objects", []), list):
            raise CordexError(man, "malformed render dataset manifest (each shard needs file, object_id, views)")
        self.offsets = np.cumsum([0] + [s["views"] for s in self.shards])
        self._cache = (None, None)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def object_ids(self) -> list[str]:
        return [o["id"] for o in self.meta["objects"]]

    def views_of(self, object_id: str) -> np.ndarray:
        return np.concatenate([np.arange(self.offsets[k], self.offsets[k + 1]) for k, s in enumerate(self.shards)
                               if s["object_id"] == object_id] or [np.zeros(0, np.int64)])

    def shard(self, k: int) -> dict:
        if self._cache[0] != k:
            path = os.path.join(self.folder, self.shards[k]["file"])
            try:
                with np.load(path, allow_pickle=False) as z:
                    self._cache = (k, {name: z[name] for name in z.files})
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
                raise CordexError(path, f"not a readable render shard ({str(e).splitlines()[0][:160]})") from None
        return self._cache[1]

    def view(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(i)
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        z = self.shard(k)
        j = i - int(self.offsets[k])
        out = {name: v[j] for name, v in z.items()}
        out["object_id"] = str(out["object_id"])
        return out


__all__ = ["DepthNoise", "Renderer", "RenderConfig", "RenderDataset", "ViewBatch", "ViewMode", "NoiseModel", "Sampling",
           "cube_views", "fibonacci_sphere", "intrinsics_from_fov", "look_at", "project", "rgb_uint8", "render_dataset", "render_job",
           "sphere_views"]
