"""A short refinement of predicted grasps with the Adapt stage's energy (the recovery's last,
optional step; ``cordex predict --refine N``, ``cordex eval --set eval.refine=N``).

Recovery puts the hand where the predicted distance matrix says; small errors in it leave fingers
a few millimetres off the surface or inside it. The refinement runs the Adapt stage's optimiser
(:class:`cordex_warp.adapt.Adapter`: its energy terms, annealed steps and final finger closing)
from the recovered grasps for a few iterations, with each finger's target the object's surface
point nearest to that finger's fingertip in its recovered grasp: the prediction says where the
fingers go, the energy makes them touch without interpenetrating. It needs the object's mesh, so
it runs where the object is known (grasps in the object's frame).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from cordex_warp.config import setting, validate
from cordex_warp.errors import CordexError


@dataclass(kw_only=True)
class RefineConfig:
    """Settings of the refinement of predicted grasps (section ``refine``)."""

    SECTION: ClassVar[str] = "refine"
    iterations: int = setting(60, min=1, max=100000, help="Adapt optimiser iterations from the recovered grasps")
    step_size: float = setting(0.002, min=0, min_exclusive=True, help="initial RMS-normalised step (metres, radians, quaternion "
                               "units): smaller than adaptation's, the start is already close")
    temperature: float = setting(1.0, min=0, help="initial Metropolis temperature (energy units): low, to keep to the prediction")

    def __post_init__(self):
        validate(self)


def fingertip_targets(hand, asset, root_pos, root_quat, q):
    """Per grasp and finger (N, F) the object's surface point nearest to the finger's fingertip
    (positions (N, F, 3), outward normals (N, F, 3)), object frame."""
    import trimesh

    tips, _ = hand.points_numpy(root_pos, root_quat, q, "fingertip")  # (N, F, 3)
    mesh = trimesh.Trimesh(np.asarray(asset.vertices), np.asarray(asset.faces), process=False)
    p, _, tri = trimesh.proximity.closest_point(mesh, tips.reshape(-1, 3))
    return p.reshape(tips.shape), np.asarray(mesh.face_normals)[tri].reshape(tips.shape)


def refine_grasps(hand, asset, root_pos, root_quat, q, cfg: RefineConfig | None = None, device=None, seed: int = 0) -> dict:
    """Refine grasps of ``hand`` on ``asset`` (poses in the object frame) with the Adapt energy;
    returns the Adapt stage's result arrays (see :meth:`Adapter.run`) in the input's order."""
    from cordex_warp.adapt import AdaptConfig, Adapter
    from cordex_warp.contacts import ContactSet

    cfg = cfg or RefineConfig()
    rp = np.asarray(root_pos, np.float64).reshape(-1, 3)
    rq = np.asarray(root_quat, np.float64).reshape(-1, 4)
    q = hand.clamp(q)
    n = len(q)
    if n == 0 or len(rp) != n or len(rq) != n:
        raise CordexError("refine", f"root_pos {rp.shape}, root_quat {rq.shape} and q {q.shape} must hold the same grasps (>= 1)")
    pos, nrm = fingertip_targets(hand, asset, rp, rq, q)
    # one candidate per grasp and finger: grasp g's target of finger f is candidate g
    contacts = ContactSet(asset.name, {f: {"position": pos[:, i], "normal": nrm[:, i], "confidence": np.ones(n)}
                                       for i, f in enumerate(hand.fingers)}, source="prediction")
    acfg = dataclasses.replace(AdaptConfig(), iterations=cfg.iterations, step_size=cfg.step_size, temperature=cfg.temperature,
                               oversample=1, seed=seed)

    class _FromPrediction(Adapter):
        def initial_grasps(self, per_object: int):
            # the hand point of each finger: its contact candidate nearest to the target
            cs, ci = self._cand_start_host, self._cand_idx_host
            pts, _ = hand.points_numpy(rp, rq, q)
            sel = np.zeros((n, len(hand.fingers)), np.int32)
            for f in range(len(hand.fingers)):
                cand = ci[cs[f]:cs[f + 1]]
                d = np.linalg.norm(pts[:, cand] - pos[:, f, None], axis=-1)
                sel[:, f] = cand[np.argmin(d, axis=1)]
            return np.zeros(n, np.int64), rp, rq, q, sel, np.tile(np.arange(n, dtype=np.int32)[:, None], (1, len(hand.fingers)))

    return _FromPrediction(hand, [asset], [contacts], device, acfg).run(n)


__all__ = ["RefineConfig", "fingertip_targets", "refine_grasps"]
