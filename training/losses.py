"""Training losses of the grasp-prediction network (:mod:`.model`): the D(R,O) terms (Wei et al.
2024: L1 on the distance matrix, CVAE KL, per-link pose, penetration) and CorDex's importance KL.

All positions are in the camera frame of the observation, metres. The pose and penetration terms
multilaterate the hand cloud's points from the predicted ``D`` and anchors
(:func:`~.recovery.multilaterate`, float64 inside) and differentiate through it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from cordex_warp.config import setting, validate
from cordex_warp.errors import CordexError

from .model import Prediction, gather_points
from .recovery import HandCloud, link_transforms, multilaterate


@dataclass(kw_only=True)
class LossWeights:
    """Weights of the loss terms (section ``loss``; the weights are unitless, D(R,O)'s defaults) and
    the lengths two terms use."""

    SECTION: ClassVar[str] = "loss"
    distance: float = setting(1.0, min=0, help="unitless weight of the mean L1 error of D (metres)")
    kl: float = setting(0.01, min=0, help="unitless weight of the CVAE KL divergence to N(0, I) (nats per sample)")
    pose: float = setting(0.01, min=0, help="unitless weight of the per-link pose error of the multilaterated hand "
                          "(metres: rotation error as the RMS motion of the link's points, plus translation error)")
    penetration: float = setting(1.0, min=0, help="unitless weight of the mean depth (metres) of multilaterated hand points "
                                 "behind the observed surface")
    importance: float = setting(1.0, min=0, help="unitless weight of the importance KL (nats per sample)")
    importance_tau: float = setting(0.02, min=0, min_exclusive=True, cli=False,
                                    help="metres: temperature of the target importance softmax(-d / tau), d the distance of "
                                         "an observed point to the nearest hand point in the grasp")
    penetration_range: float = setting(0.03, min=0, min_exclusive=True, cli=False,
                                       help="metres: only hand points this close to their nearest anchor count for penetration "
                                            "(farther ones are not behind the observed surface)")

    def __post_init__(self):
        validate(self)


def importance_target(points: torch.Tensor, hand_target: torch.Tensor, tau: float) -> torch.Tensor:
    """Log-probabilities (B, N) of the target importance ``softmax(-d_i / tau)`` over the observed
    ``points`` (B, N, 3), ``d_i`` the distance of point i to the nearest ``hand_target`` point (B, P, 3)."""
    d = torch.cdist(points, hand_target).amin(-1)
    return torch.log_softmax(-d / tau, -1)


def penetration_depth(x: torch.Tensor, anchors: torch.Tensor, normals: torch.Tensor, within: float) -> torch.Tensor:
    """Depth (B, P) of points ``x`` (B, P, 3) behind the surface of their nearest anchor (B, M, 3)
    with its outward normal (B, M, 3): ``relu(-(x - a) . n)``, zero for points farther than ``within`` from it."""
    dist, nearest = torch.cdist(x, anchors).min(-1)
    a, n = gather_points(anchors, nearest), gather_points(normals, nearest)
    depth = torch.relu(-((x - a) * n).sum(-1))
    return torch.where(dist < within, depth, torch.zeros_like(depth))


def link_second_moments(cloud: HandCloud) -> torch.Tensor:
    """(K, 3, 3) float64: per link of ``cloud.links``, the mean of ``s s^T`` over its points' positions
    ``s`` relative to their centroid (link frame, m^2): ``sqrt(tr(dR S dR^T))`` is then the RMS
    distance that the rotation difference ``dR`` moves the link's points by."""
    out = []
    for l in cloud.links:
        s = cloud.local[cloud.link == l]
        s = s - s.mean(0)
        out.append(s.T @ s / len(s))
    return torch.as_tensor(np.stack(out), dtype=torch.float64)


def grasp_losses(pred: Prediction, hand_target: torch.Tensor, cloud: HandCloud, weights: LossWeights | None = None) -> dict:
    """The loss terms of a batch {name: scalar tensor}: ``distance``, ``kl``, ``pose``,
    ``penetration``, ``importance`` and their weighted sum ``total``.

    ``hand_target`` (B, P, 3): the cloud's points in the ground-truth grasp (camera frame, metres).
    ``distance``: mean |D - |x_p - a_m|| over all pairs. ``kl``: mean over the batch of
    KL(N(mu, sigma^2) || N(0, I)) (0 without a posterior). ``pose``: per link, the Kabsch transform
    (:func:`~.recovery.link_transforms`) of the multilaterated points against that of the target
    points: the RMS distance the rotation error moves the link's points by (:func:`link_second_moments`)
    plus ``|t - t*|``, metres, mean over links and grasps (a Frobenius error alone would weigh a
    small link's noisy rotation as much as the palm's). ``penetration``: mean over
    hand points of :func:`penetration_depth` of the multilaterated points. ``importance``:
    KL(target || softmax(importance)) with :func:`importance_target`, mean over the batch (0 without
    importance logits)."""
    weights = weights or LossWeights()
    B, P = pred.D.shape[:2]
    if not isinstance(hand_target, torch.Tensor) or hand_target.shape != (B, P, 3):
        raise CordexError(f"hand_target {tuple(getattr(hand_target, 'shape', ()))}", f"expected ({B}, {P}, 3) like D's first axes")
    if len(cloud) != P:
        raise CordexError(f"hand cloud of '{cloud.hand}'", f"has {len(cloud)} points, D has {P}")
    zero = pred.D.new_zeros(())
    terms = {"distance": (pred.D - torch.cdist(hand_target, pred.anchors)).abs().mean()}
    if pred.mu is not None:
        kl = -0.5 * (1 + pred.logvar - pred.mu.square() - pred.logvar.exp()).sum(-1)
        terms["kl"] = kl.mean()
    else:
        terms["kl"] = zero
    x64, _ = multilaterate(pred.anchors.double(), pred.D.double())
    R, t = link_transforms(cloud, x64)
    R_true, t_true = link_transforms(cloud, hand_target.detach().double())
    dR = R - R_true
    rot = (torch.einsum("bkij,kjl,bkil->bk", dR, link_second_moments(cloud).to(dR), dR) + 1e-12).sqrt()
    trans = ((t - t_true).square().sum(-1) + 1e-12).sqrt()
    terms["pose"] = (rot + trans).mean().to(pred.D.dtype)
    x = x64.to(pred.D.dtype)
    terms["penetration"] = penetration_depth(x, pred.anchors, pred.anchor_normals, weights.penetration_range).mean()
    if pred.importance is not None:
        target = importance_target(pred.points, hand_target.detach(), weights.importance_tau)
        logp = torch.log_softmax(pred.importance, -1)
        terms["importance"] = (target.exp() * (target - logp)).sum(-1).mean()
    else:
        terms["importance"] = zero
    terms["total"] = sum(getattr(weights, k) * terms[k] for k in ("distance", "kl", "pose", "penetration", "importance"))
    return terms


__all__ = ["LossWeights", "grasp_losses", "importance_target", "penetration_depth", "link_second_moments"]
