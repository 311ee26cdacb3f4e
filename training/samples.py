"""Training samples of the grasp predictor: one single-view RGB-D observation of an object at a
random pose, paired with one verified successful grasp of that object, both in the camera frame.

Two sources, one interface (``source.batch(step, size)`` -> :class:`TrainingBatch`, a pure function
of the source's settings, the step and the rank: a resumed training sees the batches an
uninterrupted one saw):

* :class:`RenderedSamples` renders every batch on the device with the Warp renderer (the paper's
  set-up: the object at a random pose in a 1 m cube, a random camera looking at it, depth noise,
  the object mask from the renderer); the renderer's buffers reach torch through ``wp.to_torch``
  without a copy. The default on a GPU: no dataset files are needed.
* :class:`DatasetSamples` reads the views of a run's render dataset (``RUN/renders``).

Both turn images into an :class:`Observation` with :func:`observation_from_images`, the function
``cordex predict`` uses on a user's observation, so training and prediction see the same points:
``num_points`` pixels of the object mask with depth, back-projected into the camera frame (OpenCV
convention: x right, y down, z forward, pixel centres at +0.5), normals estimated from the depth
image (as a real camera gives no normals), the RGB image beside them. Grasps come from a run's
adapted grasp sets and their verification results (:func:`verified_grasps`); only grasps that
succeeded (stable, functional, no avoidance contact) are used.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from cordex_warp.config import Choice, setting, validate
from cordex_warp.errors import CordexError
from cordex_warp.render import NoiseModel
from cordex_warp.transforms import pose_inv, pose_mul


class SampleSource(Choice):
    """Where training samples come from."""

    AUTO = "auto"  # render on a GPU; on the CPU the run's render dataset when it has one, else render
    RENDER = "render"  # rendered on the device, every batch
    DATASET = "dataset"  # the views of the run's render dataset


@dataclass(kw_only=True)
class SampleConfig:
    """Settings of the predictor's training samples (section ``samples``)."""

    SECTION: ClassVar[str] = "samples"
    source: SampleSource = setting(SampleSource.AUTO, choices=SampleSource,
                                   help="render: every batch rendered on the device; dataset: the run's render dataset "
                                        "(RUN/renders); auto: render on a GPU, else the dataset when the run has one")
    width: int = setting(256, min=16, max=2048, help="rendered image width, pixels (source render)")
    height: int = setting(256, min=16, max=2048, help="rendered image height, pixels (source render)")
    fov_deg: float = setting(45.0, min=1.0, max=170.0, help="vertical field of view of rendered views, degrees")
    min_distance: float = setting(0.35, min=0.05, max=10.0, help="metres: nearest camera distance to the object (source render)")
    max_distance: float = setting(0.7, min=0.05, max=10.0, help="metres: farthest camera distance to the object (source render)")
    noise: NoiseModel = setting(NoiseModel.STEREO, choices=NoiseModel, help="depth noise of rendered views")
    seed: int = setting(0, min=0, help="seed of the sample stream (poses, cameras, grasps, point picks)")

    def __post_init__(self):
        validate(self)
        if self.min_distance > self.max_distance:
            raise CordexError("samples.min_distance", f"{self.min_distance} m is beyond samples.max_distance {self.max_distance} m")


# ---------------------------------------------------------------------------------------------- observations
@dataclass
class Observation:
    """A batch of single-view observations in the camera frame: ``points`` (B, N, 3) metres,
    ``normals`` (B, N, 3) unit, towards the camera (zero where the depth gives none), ``rgb``
    (B, 3, H, W) in [0, 1], ``intrinsics`` (B, 4) fx, fy, cx, cy (pixels), ``pixels`` (B, N) the flat
    pixel index (``y * W + x``) of each point."""

    points: torch.Tensor
    normals: torch.Tensor
    rgb: torch.Tensor
    intrinsics: torch.Tensor
    pixels: torch.Tensor

    def to(self, device) -> "Observation":
        return Observation(*(t.to(device) for t in (self.points, self.normals, self.rgb, self.intrinsics, self.pixels)))

    def repeat(self, k: int) -> "Observation":
        """Each observation ``k`` times in a row (b-major)."""
        return Observation(*(t.repeat_interleave(k, 0) for t in (self.points, self.normals, self.rgb, self.intrinsics, self.pixels)))


def point_map(depth: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Camera-frame points (B, H, W, 3) of depth images (B, H, W) (metres along z; 0 = none)."""
    B, H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, device=depth.device, dtype=depth.dtype),
                          torch.arange(W, device=depth.device, dtype=depth.dtype), indexing="ij")
    fx, fy, cx, cy = (intrinsics[:, i, None, None].to(depth.dtype) for i in range(4))
    return torch.stack([(u + 0.5 - cx) / fx * depth, (v + 0.5 - cy) / fy * depth, depth], -1)


def depth_normals(points: torch.Tensor, valid: torch.Tensor, max_jump: float = 0.02) -> torch.Tensor:
    """Unit normals (B, H, W, 3) of a point map (B, H, W, 3) by central differences, turned towards
    the camera; zero where a neighbour has no depth or lies more than ``max_jump`` metres away in
    depth (an occlusion edge)."""
    P = torch.nn.functional.pad(points.permute(0, 3, 1, 2), (1, 1, 1, 1), mode="replicate").permute(0, 2, 3, 1)
    ok = torch.nn.functional.pad(valid[:, None].float(), (1, 1, 1, 1))[:, 0] > 0
    dx = P[:, 1:-1, 2:] - P[:, 1:-1, :-2]
    dy = P[:, 2:, 1:-1] - P[:, :-2, 1:-1]
    good = valid & ok[:, 1:-1, 2:] & ok[:, 1:-1, :-2] & ok[:, 2:, 1:-1] & ok[:, :-2, 1:-1]
    good &= (dx[..., 2].abs() < 2 * max_jump) & (dy[..., 2].abs() < 2 * max_jump)
    n = torch.cross(dx, dy, dim=-1)
    norm = n.norm(dim=-1, keepdim=True)
    good &= norm[..., 0] > 0
    n = n / norm.clamp_min(1e-12)
    n = torch.where((n * points).sum(-1, keepdim=True) > 0, -n, n)
    return torch.where(good[..., None], n, torch.zeros_like(n))


def observation_from_images(depth, rgb, mask, intrinsics, num_points: int, generator: torch.Generator | None = None,
                            where: str = "observation") -> Observation:
    """Observations from images: ``depth`` (B, H, W) metres (0 where missing), ``rgb`` (B, H, W, 3)
    uint8 or float in [0, 1], ``mask`` (B, H, W) (> 0 on the object), ``intrinsics`` (B, 4). Picks
    ``num_points`` object pixels with depth uniformly at random without replacement (an object with
    fewer such pixels repeats them); bad input raises :class:`CordexError` naming ``where``."""
    depth = torch.as_tensor(depth)
    if depth.ndim == 2:
        depth, rgb, mask, intrinsics = (torch.as_tensor(x)[None] for x in (depth, rgb, mask, intrinsics))
    rgb, mask, intrinsics = torch.as_tensor(rgb), torch.as_tensor(mask), torch.as_tensor(intrinsics)
    if depth.ndim != 3:
        raise CordexError(f"{where} depth", f"expected an (H, W) image, got shape {tuple(depth.shape[1:])}")
    B, H, W = depth.shape
    if tuple(mask.shape) != (B, H, W):
        raise CordexError(f"{where} mask", f"shape {tuple(mask.shape[1:])} does not match the depth image {(H, W)}")
    if tuple(rgb.shape) != (B, H, W, 3):
        raise CordexError(f"{where} rgb", f"expected ({H}, {W}, 3) colours, got shape {tuple(rgb.shape[1:])}")
    if tuple(intrinsics.shape) != (B, 4):
        raise CordexError(f"{where} intrinsics", f"expected 4 values fx, fy, cx, cy, got shape {tuple(intrinsics.shape[1:])}")
    depth = depth.float()
    intrinsics = intrinsics.to(device=depth.device, dtype=torch.float32)
    if not bool(torch.isfinite(depth).all()):
        raise CordexError(f"{where} depth", "has NaN or infinite values (write 0 where the camera has no depth)")
    if not bool(torch.isfinite(intrinsics).all()) or bool((intrinsics[:, :2] <= 0).any()):
        raise CordexError(f"{where} intrinsics", "fx and fy must be positive and finite")
    valid = (depth > 0) & (mask.to(depth.device) > 0)
    count = valid.reshape(B, -1).sum(1)
    if bool((count == 0).any()):
        b = int(torch.nonzero(count == 0)[0, 0])
        raise CordexError(f"{where} mask" + (f" (view {b})" if B > 1 else ""), "has no object pixel with depth: nothing to grasp")
    pm = point_map(depth, intrinsics)
    nm = depth_normals(pm, valid)
    score = torch.rand((B, H * W), generator=generator, device=depth.device)
    score = torch.where(valid.reshape(B, -1), score, torch.full_like(score, -1.0))
    k = min(num_points, H * W)
    idx = score.topk(k, dim=1).indices  # the valid pixels first, in random order
    j = torch.arange(num_points, device=depth.device)
    idx = torch.gather(idx, 1, (j[None] % count.clamp_max(k)[:, None]))  # fewer valid pixels than points: repeat them
    gather = lambda m: torch.gather(m.reshape(B, H * W, 3), 1, idx[..., None].expand(-1, -1, 3))  # noqa: E731
    col = rgb.to(depth.device)
    col = col.float() / 255.0 if not torch.is_floating_point(col) else col.float()
    return Observation(points=gather(pm), normals=gather(nm), rgb=col.permute(0, 3, 1, 2).contiguous(), intrinsics=intrinsics,
                       pixels=idx)


# ---------------------------------------------------------------------------------------------- grasps
@dataclass
class ObjectGrasps:
    """The verified successful grasps of one object of a run (poses in the object frame)."""

    object_id: str
    category: str
    path: str
    split: str
    root_pos: np.ndarray  # (K, 3)
    root_quat: np.ndarray  # (K, 4) w, x, y, z
    q: np.ndarray  # (K, dof)


def verified_grasps(run_path: str, hand, split: str | None = None, categories=None, require: bool = True) -> list[ObjectGrasps]:
    """The objects of run ``run_path`` (of ``split``, of ``categories``) with at least one verified
    successful grasp of ``hand`` (a HandModel), in id order. Reads ``grasps/<hand>/<id>.npz`` and
    ``verify/<hand>/<id>.npz`` (checked to be the verification of that grasp set)."""
    from cordex_warp.grasps import GraspSet
    from cordex_warp.rundir import RunDir
    from cordex_warp.verify import VerifyResults

    if not os.path.isfile(os.path.join(run_path, "run.json")):
        raise CordexError(run_path, "not a run directory (no run.json): make one with `cordex run --out DIR`")
    run = RunDir.open(run_path, create=False)
    reg = run.objects
    cats = sorted({r["category"] for r in reg.values()})
    for c in categories or ():
        if c not in cats:
            raise CordexError(f"--category {c}", f"the run has no objects of this category (categories: {', '.join(cats)})")
    out, looked = [], 0
    for oid in sorted(reg):
        r = reg[oid]
        if (split is not None and r.get("split") != split) or (categories and r["category"] not in categories):
            continue
        looked += 1
        gp, vp = run.path(f"grasps/{hand.name}/{oid}.npz"), run.path(f"verify/{hand.name}/{oid}.npz")
        if not (os.path.isfile(gp) and os.path.isfile(vp)):
            continue
        gs = GraspSet.load(gp)
        if gs.hand != hand.name:
            raise CordexError(gp, f"holds grasps of hand '{gs.hand}', not '{hand.name}'")
        res = VerifyResults.load(vp).check_for(gp, vp)
        ok = np.asarray(res.arrays["success"], bool)
        if len(ok) != len(gs):
            raise CordexError(vp, f"has {len(ok)} verdicts for {len(gs)} grasps")
        if not ok.any():
            continue
        a = gs.arrays
        out.append(ObjectGrasps(oid, r["category"], run.path(r["path"]), r.get("split", ""), np.asarray(a["root_pos"])[ok],
                                np.asarray(a["root_quat"])[ok], hand.check_q(np.asarray(a["q"])[ok], gp)))
    if require and not out:
        what = f"{split} " if split else ""
        raise CordexError(run_path, f"none of its {looked} {what}objects has a verified successful {hand.name} grasp "
                                    "(run the adapt and verify stages first)")
    return out


@dataclass
class TrainingBatch:
    """Observations and their grasps in the camera frame: ``hand_points`` (B, P, 3) the hand's
    D(R,O) cloud in the grasp pose, ``root_pos`` (B, 3), ``root_quat`` (B, 4) w, x, y, z, ``q`` (B, dof);
    ``object_ids`` (B,), ``cam_pose`` / ``object_pose`` (B, 7) world poses (position + wxyz)."""

    obs: Observation
    hand_points: torch.Tensor
    root_pos: torch.Tensor
    root_quat: torch.Tensor
    q: torch.Tensor
    object_ids: list = field(default_factory=list)
    cam_pose: np.ndarray = None
    object_pose: np.ndarray = None


def grasps_in_camera(root_pos, root_quat, object_pose, cam_pose) -> tuple[np.ndarray, np.ndarray]:
    """Hand root poses (object frame) in the camera frame, for objects at ``object_pose`` and
    cameras at ``cam_pose`` (camera-to-world, position + wxyz, (B, 7))."""
    cp, cq = pose_inv(cam_pose[:, :3], cam_pose[:, 3:7])
    op, oq = pose_mul(cp, cq, object_pose[:, :3], object_pose[:, 3:7])
    return pose_mul(op, oq, root_pos, root_quat)


def _stream_rng(seed: int, stream: int, step: int, rank: int) -> tuple[np.random.Generator, int]:
    ss = np.random.SeedSequence([int(seed), int(stream), int(step), int(rank)])
    return np.random.default_rng(ss), int(ss.generate_state(1)[0])


class _Samples:
    """What both sources share: the objects and their grasps, the hand cloud, the batch assembly."""

    def __init__(self, objects: list[ObjectGrasps], hand, cloud, cfg: SampleConfig, num_points: int, device="cpu", stream: int = 0):
        if not objects:
            raise CordexError("training samples", "no objects with verified successful grasps")
        self.objects, self.hand, self.cloud, self.cfg = objects, hand, cloud, cfg
        self.num_points, self.stream = int(num_points), int(stream)
        self.device = torch.device(device)

    def _pick(self, rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray]:
        """``size`` (object, grasp) pairs: objects uniformly, then one of the object's grasps uniformly."""
        o = rng.integers(0, len(self.objects), size)
        g = np.array([rng.integers(0, len(self.objects[i].q)) for i in o], np.int64)
        return o, g

    def _batch(self, obs: Observation, o, g, object_pose, cam_pose) -> TrainingBatch:
        rp = np.stack([self.objects[i].root_pos[j] for i, j in zip(o, g)])
        rq = np.stack([self.objects[i].root_quat[j] for i, j in zip(o, g)])
        q = np.stack([self.objects[i].q[j] for i, j in zip(o, g)])
        cp, cq = grasps_in_camera(rp, rq, object_pose, cam_pose)
        hp = self.cloud.world(self.hand, cp, cq, q)
        t = lambda x: torch.as_tensor(np.asarray(x, np.float32), device=self.device)  # noqa: E731
        return TrainingBatch(obs=obs, hand_points=t(hp), root_pos=t(cp), root_quat=t(cq), q=t(q),
                             object_ids=[self.objects[i].object_id for i in o], cam_pose=cam_pose, object_pose=object_pose)


class RenderedSamples(_Samples):
    """Samples rendered on the device, every batch (Warp renderer, zero-copy to torch)."""

    def __init__(self, objects, hand, cloud, cfg: SampleConfig, num_points: int, device="cpu", stream: int = 0):
        import warp as wp

        from cordex_warp.render import Renderer
        from cordex_warp.scenes.object_usd import read_object_usd
        from cordex_warp.warp_setup import init_warp

        super().__init__(objects, hand, cloud, cfg, num_points, device, stream)
        self.wp_device = init_warp(str(device))
        self.device = torch.device(wp.device_to_torch(self.wp_device))
        self.renderer = Renderer([read_object_usd(o.path) for o in objects], self.wp_device)
        self._out = None

    def batch(self, step: int, size: int, rank: int = 0) -> TrainingBatch:
        import warp as wp

        from cordex_warp.render import DepthNoise, cube_views

        cfg = self.cfg
        rng, seed = _stream_rng(cfg.seed, self.stream, step, rank)
        o, g = self._pick(rng, size)
        views = cube_views(np.arange(len(self.objects)), size, rng, cfg.width, cfg.height, cfg.fov_deg,
                           (cfg.min_distance, cfg.max_distance), objects=o)
        self._out = self.renderer.render(views, DepthNoise.preset(cfg.noise.value), seed=seed % (2 ** 31), out=self._out,
                                         require_visible=False)
        tt = lambda a: wp.to_torch(a)  # noqa: E731  (zero-copy views of the renderer's buffers)
        gen = torch.Generator(device=self.device)
        gen.manual_seed(seed)
        obs = observation_from_images(tt(self._out["depth"]), tt(self._out["rgb"]), tt(self._out["mask"]),
                                      torch.as_tensor(views.intrinsics, dtype=torch.float32, device=self.device),
                                      self.num_points, gen, where=f"rendered batch {step}")
        object_pose = np.array([inst[0][1] for inst in views.instances], np.float64)
        return self._batch(obs, o, g, object_pose, views.cam_pose)


class DatasetSamples(_Samples):
    """Samples from the views of a render dataset (a run's ``renders`` folder): for each view drawn,
    one of its object's verified successful grasps."""

    def __init__(self, dataset_path: str, objects, hand, cloud, cfg: SampleConfig, num_points: int, device="cpu", stream: int = 0):
        from cordex_warp.render import RenderDataset

        super().__init__(objects, hand, cloud, cfg, num_points, device, stream)
        self.data = RenderDataset(dataset_path)
        self.views = [self.data.views_of(ob.object_id) for ob in objects]
        missing = [ob.object_id for ob, v in zip(objects, self.views) if len(v) == 0]
        if missing:
            raise CordexError(dataset_path, f"the render dataset has no views of {', '.join(missing[:5])}"
                                            f"{' ...' if len(missing) > 5 else ''} (render them, or train with --set samples.source=render)")

    def batch(self, step: int, size: int, rank: int = 0) -> TrainingBatch:
        rng, seed = _stream_rng(self.cfg.seed, self.stream, step, rank)
        o, g = self._pick(rng, size)
        vs = [self.data.view(int(self.views[i][rng.integers(0, len(self.views[i]))])) for i in o]
        if len({v["depth"].shape for v in vs}) != 1:
            raise CordexError(self.data.folder, "its views have different image sizes")
        st = lambda k: np.stack([v[k] for v in vs])  # noqa: E731
        gen = torch.Generator()
        gen.manual_seed(seed)
        obs = observation_from_images(torch.from_numpy(st("depth")), torch.from_numpy(st("rgb")),
                                      torch.from_numpy(st("mask").astype(np.int32)), torch.from_numpy(st("intrinsics").astype(np.float32)),
                                      self.num_points, gen, where=f"{self.data.folder} batch {step}")
        return self._batch(obs.to(self.device), o, g, st("object_pose").astype(np.float64), st("cam_pose").astype(np.float64))


def make_source(run_path: str, hand, cloud, cfg: SampleConfig, num_points: int, device="cpu", split: str = "train",
                categories=None, stream: int = 0) -> _Samples:
    """The sample source of ``cfg.source`` over the ``split`` objects of run ``run_path``."""
    objects = verified_grasps(run_path, hand, split, categories)
    src = cfg.source
    has_renders = os.path.isfile(os.path.join(run_path, "renders", "manifest.json"))
    if src == SampleSource.AUTO:
        src = SampleSource.RENDER if str(device).startswith("cuda") or not has_renders else SampleSource.DATASET
    if src == SampleSource.DATASET:
        return DatasetSamples(run_path, objects, hand, cloud, cfg, num_points, device, stream)
    return RenderedSamples(objects, hand, cloud, cfg, num_points, device, stream)


__all__ = ["SampleSource", "SampleConfig", "Observation", "ObjectGrasps", "TrainingBatch", "DatasetSamples", "RenderedSamples",
           "depth_normals", "grasps_in_camera", "make_source", "observation_from_images", "point_map", "verified_grasps"]
