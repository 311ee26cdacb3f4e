"""Grasps from one RGB-D observation with a trained predictor (``cordex predict``).

An observation file (``.npz``, readable with NumPy alone):

=================  ===============  ======================================================
key                shape / dtype    meaning
=================  ===============  ======================================================
``depth``          (H, W) float     metres along the optical axis, 0 where the camera has none
``rgb``            (H, W, 3) uint8  colour image registered to the depth
``mask``           (H, W) int       > 0 on the object to grasp
``intrinsics``     (4,) float       fx, fy, cx, cy in pixels (OpenCV: x right, y down, z forward)
``cam_pose``       (7,) float       optional: camera-to-world pose, position + (w, x, y, z)
``object_pose``    (7,) float       optional: the object's world pose (with ``cam_pose``, the
                                    grasps can be written in the object's frame)
``object``         str              optional: the object's cordex USD file
=================  ===============  ======================================================

The predictor samples ``num_points`` object pixels as in training (:func:`observation_from_images`),
predicts ``K`` D(R,O) matrices (one CVAE latent sample each) and recovers grasps from them
(multilateration, per-link Kabsch, IK: :mod:`.recovery`). With the object known (``--object`` or
the file's ``object``, and both poses) the result is a grasp set in the object's frame that
``cordex verify``, ``view`` and ``export-usd`` take unchanged; without it, the grasps are written in
the camera frame (``meta.frame = "camera"``, no object).
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

from cordex_warp.config import to_dict
from cordex_warp.errors import CordexError

OBS_KEYS = ("depth", "rgb", "mask", "intrinsics")


def read_observation(path: str) -> dict:
    """An observation file, checked (keys, shapes, finite depth, a non-empty mask)."""
    import zipfile

    if not os.path.isfile(path):
        raise CordexError(path, "no such observation file")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise CordexError(path, f"not a readable observation (.npz) ({str(e).splitlines()[0][:160]})") from None
    missing = [k for k in OBS_KEYS if k not in d]
    if missing:
        raise CordexError(path, f"observation lacks {', '.join(missing)} (needs {', '.join(OBS_KEYS)})")
    depth, rgb, mask, k = d["depth"], d["rgb"], d["mask"], np.asarray(d["intrinsics"], np.float64).reshape(-1)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise CordexError(f"{path} depth", f"expected an (H, W) float image in metres, got {depth.dtype} {depth.shape}")
    if not np.all(np.isfinite(depth)):
        raise CordexError(f"{path} depth", f"has {int((~np.isfinite(depth)).sum())} NaN or infinite values (write 0 where the camera has no depth)")
    if rgb.shape != depth.shape + (3,):
        raise CordexError(f"{path} rgb", f"expected {depth.shape + (3,)} colours, got {rgb.shape}")
    if mask.shape != depth.shape:
        raise CordexError(f"{path} mask", f"shape {mask.shape} does not match the depth image {depth.shape}")
    if not ((mask > 0) & (depth > 0)).any():
        raise CordexError(f"{path} mask", "has no object pixel with depth: nothing to grasp")
    if k.shape != (4,) or not np.all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
        raise CordexError(f"{path} intrinsics", f"expected fx, fy, cx, cy with positive focal lengths, got {k.tolist()}")
    out = {"depth": depth.astype(np.float32), "rgb": rgb, "mask": mask.astype(np.int32), "intrinsics": k}
    for key in ("cam_pose", "object_pose"):
        if key in d:
            p = np.asarray(d[key], np.float64).reshape(-1)
            if p.shape != (7,) or not np.all(np.isfinite(p)) or np.linalg.norm(p[3:]) < 1e-9:
                raise CordexError(f"{path} {key}", f"expected a position and a (w, x, y, z) quaternion (7 finite values), got {p.tolist()}")
            out[key] = p
    if "object" in d:
        out["object"] = str(d["object"])
        if not os.path.isabs(out["object"]):
            out["object"] = os.path.join(os.path.dirname(os.path.abspath(path)), out["object"])
    return out


def write_observation(path: str, obs: dict):
    """Write an observation file (keys above; ``object`` relative to the file)."""
    from cordex_warp.npz_io import atomic_savez

    d = {k: np.asarray(obs[k]) for k in OBS_KEYS}
    for k in ("cam_pose", "object_pose"):
        if obs.get(k) is not None:
            d[k] = np.asarray(obs[k], np.float64)
    if obs.get("object"):
        d["object"] = np.array(os.path.relpath(os.path.abspath(obs["object"]), os.path.dirname(os.path.abspath(path))))
    atomic_savez(path, compressed=True, **d)


def parse_pose(text: str, what: str = "--pose") -> np.ndarray:
    """``x,y,z`` or ``x,y,z,qw,qx,qy,qz`` (metres; a wxyz quaternion, normalised)."""
    try:
        v = np.array([float(t) for t in text.split(",")], np.float64)
    except ValueError:
        raise CordexError(f"{what} {text}", "expected x,y,z or x,y,z,qw,qx,qy,qz (numbers)") from None
    if v.shape not in ((3,), (7,)) or not np.all(np.isfinite(v)):
        raise CordexError(f"{what} {text}", "expected 3 or 7 finite numbers: x,y,z[,qw,qx,qy,qz]")
    if len(v) == 3:
        v = np.concatenate([v, [1.0, 0, 0, 0]])
    if np.linalg.norm(v[3:]) < 1e-9:
        raise CordexError(f"{what} {text}", "the quaternion is zero")
    v[3:] /= np.linalg.norm(v[3:])
    return v


def render_observation(object_path: str, pose: np.ndarray, camera: np.ndarray | None = None, width: int = 256, height: int = 256,
                       fov_deg: float = 45.0, noise: str = "stereo", seed: int = 0, device=None) -> dict:
    """An observation of the object file ``object_path`` at world ``pose`` (7,), rendered with the
    Warp renderer from camera position ``camera`` (3,) looking at the object (default: 0.5 m away
    along (1, -1, 1))."""
    from cordex_warp.render import DepthNoise, Renderer, ViewBatch, intrinsics_from_fov, look_at, rgb_uint8
    from cordex_warp.scenes.object_usd import read_object_usd
    from cordex_warp.warp_setup import init_warp

    if not os.path.isfile(object_path):
        raise CordexError(object_path, "no such object file")
    asset = read_object_usd(object_path)
    dev = init_warp(device)
    eye = pose[:3] + 0.5 * np.array([1.0, -1.0, 1.0]) / np.sqrt(3) if camera is None else np.asarray(camera, np.float64)
    if np.linalg.norm(eye - pose[:3]) < 1e-6:
        raise CordexError("--camera", "is at the object's position")
    k = intrinsics_from_fov(width, height, fov_deg)
    vb = ViewBatch(width, height, k[None], look_at(eye, pose[:3])[None], [[(0, pose)]])
    out = Renderer([asset], dev).render(vb, DepthNoise.preset(noise), seed=seed, require_visible=False)
    mask = out["mask"].numpy()[0]
    if not (mask > 0).any():
        raise CordexError(f"--camera {eye.tolist()}", "the object is not in view")
    return {"depth": out["depth"].numpy()[0].astype(np.float32), "rgb": rgb_uint8(out["rgb"].numpy()[0]),
            "mask": mask.astype(np.int32), "intrinsics": k, "cam_pose": vb.cam_pose[0], "object_pose": np.asarray(pose, np.float64),
            "object": os.path.abspath(object_path)}


class Predictor:
    """A trained predictor on a device: the model, its hand and cloud, and grasp recovery.

    >>> p = Predictor("train_out/best.pt", device="cuda:0")
    >>> res = p(read_observation("obs.npz"), num=8)   # grasps in the camera frame
    """

    def __init__(self, checkpoint: str, device: str | None = None, hand: str | None = None, recovery=None):
        from cordex_warp.hands import load_hand

        from .recovery import GraspRecovery, RecoveryConfig
        from .train import build_model, load_checkpoint

        ck = load_checkpoint(checkpoint)
        if hand is not None and hand != ck["hand"]:
            raise CordexError(f"--hand {hand}", f"the checkpoint {checkpoint} predicts grasps of hand '{ck['hand']}'")
        self.hand = load_hand(ck["hand"])
        if self.hand.dof != int(ck["dof"]):
            raise CordexError(checkpoint, f"was trained for a {ck['dof']}-joint '{ck['hand']}' hand; this one has {self.hand.dof} joints")
        self.device = torch.device(device if device and str(device).startswith("cuda") else "cpu")
        self.model, self.cloud = build_model(ck, checkpoint)
        if len(self.cloud.link) and self.cloud.link.max() >= len(self.hand.links):
            raise CordexError(checkpoint, f"its hand cloud names links this '{self.hand.name}' hand does not have")
        self.model.to(self.device).eval()
        self.step = int(ck["step"])
        self.categories = list(ck.get("categories", []))  # what it was trained on
        self.settings = ck.get("settings", {})
        self.checkpoint = checkpoint
        rcfg = recovery or RecoveryConfig(num_points=len(self.cloud.link))
        self.recovery = GraspRecovery(self.hand, rcfg, device=self.device, cloud=self.cloud)

    def observation(self, obs: dict, seed: int = 0):
        from .samples import observation_from_images

        g = torch.Generator(device=self.device)
        g.manual_seed(int(seed))
        t = lambda a: torch.as_tensor(np.asarray(a), device=self.device)  # noqa: E731
        return observation_from_images(t(obs["depth"]), t(obs["rgb"]), t(obs["mask"]), t(np.asarray(obs["intrinsics"], np.float32)),
                                       self.model.cfg.num_points, g)

    def __call__(self, obs: dict, num: int = 8, seed: int = 0) -> dict:
        """``num`` grasps for the observation ``obs`` (a dict as :func:`read_observation` returns), in
        the camera frame; the recovery's arrays and ``seconds_model`` / ``seconds_recovery`` / ``seconds``."""
        if num < 1:
            raise CordexError(f"--num {num}", "must be at least 1")
        t0 = time.perf_counter()
        o = self.observation(obs, seed)
        torch.manual_seed(int(seed))
        with torch.no_grad():
            pred = self.model.predict(o.points, o.normals, o.rgb, o.intrinsics, num)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        t1 = time.perf_counter()
        res = self.recovery(pred.anchors.double(), pred.D.double())
        t2 = time.perf_counter()
        res.update(seconds_model=t1 - t0, seconds_recovery=t2 - t1, seconds=t2 - t0)
        return res


def to_object_frame(res: dict, cam_pose: np.ndarray, object_pose: np.ndarray) -> dict:
    """Recovered grasps (camera frame) expressed in the object's frame."""
    from cordex_warp.transforms import pose_inv, pose_mul

    op, oq = pose_inv(object_pose[None, :3], object_pose[None, 3:7])
    wp_, wq = pose_mul(cam_pose[None, :3], cam_pose[None, 3:7], res["root_pos"], res["root_quat"])
    rp, rq = pose_mul(op, oq, wp_, wq)
    return dict(res, root_pos=rp, root_quat=rq)


def refined(predictor: Predictor, res: dict, asset, refine, device=None, seed: int = 0) -> dict:
    """Object-frame recovered grasps ``res`` refined with the Adapt energy (:mod:`.refine`)."""
    from .refine import refine_grasps

    r = refine_grasps(predictor.hand, asset, res["root_pos"], res["root_quat"], res["q"], refine, device, seed)
    return dict(res, root_pos=r["root_pos"], root_quat=r["root_quat"], q=predictor.hand.clamp(r["q"]))


def write_predicted_grasps(path: str, predictor: Predictor, res: dict, obs: dict, object_path: str | None = None, refine=None,
                           device=None):
    """Write recovered grasps: a grasp set on the object (object frame) when the object and both
    poses are known, else a camera-frame grasp set without an object; with ``refine`` (a
    :class:`~.refine.RefineConfig`, object known) refined first. Returns (GraspSet, frame)."""
    from cordex_warp.errors import check_output
    from cordex_warp.grasps import pose_grasp_set

    from .recovery import recovered_grasp_set

    obj = object_path or obs.get("object")
    check_output(path, "file", (".npz",), inputs=tuple(p for p in (obj,) if p))
    if obj:
        if obs.get("cam_pose") is None or obs.get("object_pose") is None:
            raise CordexError("--object", "the observation has no cam_pose and object_pose: the grasps cannot be placed on the object")
        from cordex_warp.scenes.object_usd import read_object_usd

        asset = read_object_usd(obj)
        res = to_object_frame(res, obs["cam_pose"], obs["object_pose"])
        if refine is not None:
            res = refined(predictor, res, asset, refine, device)
        gs = recovered_grasp_set(predictor.hand, res, obj, predictor.recovery.cfg, asset=asset)
        if refine is not None:
            gs.meta["refine"] = to_dict(refine)
        frame = "object"
    else:
        if refine is not None:
            raise CordexError("--refine", "needs the object (--object, or an observation that names it): the Adapt energy needs its mesh")
        r = np.asarray(res["residual_mm"], np.float64) / 1000
        gs = pose_grasp_set(predictor.hand, res["root_pos"], res["root_quat"], res["q"], stage="predict", frame="camera",
                            terms=["recovery_residual"], intrinsics=np.asarray(obs["intrinsics"]).tolist())
        gs.arrays.update(terms=r[:, None], energy=r, energy_initial=np.asarray(res["residual_initial_mm"], np.float64) / 1000,
                         penetration=np.full(len(r), np.nan))
        frame = "camera"
    gs.meta.update(stage="predict", checkpoint=os.path.abspath(predictor.checkpoint), checkpoint_step=predictor.step)
    gs.save(path)
    return gs, frame


__all__ = ["OBS_KEYS", "Predictor", "parse_pose", "read_observation", "refined", "render_observation", "to_object_frame",
           "write_observation",
           "write_predicted_grasps"]
