"""Grasp recovery from a D(R,O) distance matrix: the step of the CorDex / D(R,O) predictor that
turns a predicted hand-object distance matrix into a grasp (Wei et al. 2024, "D(R,O) Grasp").

The predictor works on two point clouds: ``P`` points fixed on the hand's links (:func:`hand_cloud`,
sampled once per hand in a canonical pose, each point remembering its link) and ``M`` points on the
object (the anchors). It predicts ``D[b, p, m]``, the distance of hand point ``p`` to object point
``m`` in grasp ``b``. Recovery (:func:`recover_grasps`, :class:`GraspRecovery`):

1. **Multilateration** (:func:`multilaterate`): every hand point's position from its ``M`` distances,
   in closed form by weighted linear least squares (the range equations minus their weighted mean).
2. **Per-link Kabsch** (:func:`kabsch`, :func:`link_transforms`): the rigid transform of each link
   that best maps its points (link frame) onto their multilaterated positions.
3. **IK** (:func:`solve_ik`): the root pose and the actuated joint angles (mimic joints follow their
   leaders; limits kept) whose FK places each link's points where its Kabsch transform puts them:
   batched Levenberg-Marquardt steps with the analytic point Jacobian, joint steps clipped.

Everything is batched over grasps in torch (float64 by default). Poses are in the frame of the
object points (the object frame of a grasp set): root position in metres, root quaternion
(w, x, y, z). :func:`recovered_grasp_set` / :func:`write_recovered_grasps` make the grasp-set file
that ``cordex verify`` / ``view`` / ``export-usd`` read.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

from cordex_warp.config import Choice, setting, to_dict, validate
from cordex_warp.errors import CordexError
from cordex_warp.geometry import farthest_point_sampling

from .kinematics import TorchHandFK, quat_wxyz_mul, rotvec_to_quat_wxyz


class Weighting(Choice):
    """How multilateration weighs each hand point's anchor equations."""

    NONE = "none"
    INVERSE_SQUARE = "inverse_square"


@dataclass(kw_only=True)
class RecoveryConfig:
    """Settings of grasp recovery from a D(R,O) distance matrix (section ``recovery``; no stage command reads it yet)."""

    SECTION: ClassVar[str] = "recovery"
    num_points: int = setting(512, min=3, max=65536, help="hand points of the D(R,O) cloud: farthest-point samples over the "
                              "surfaces of the links' collision primitives")
    min_link_points: int = setting(4, min=3, max=256, cli=False, help="every link with geometry keeps at least this many "
                                   "points (Kabsch needs 3 non-collinear)")
    oversample: int = setting(8, min=1, max=256, cli=False, help="random surface samples per cloud point that the FPS picks from")
    seed: int = setting(0, min=0, help="seed of the random surface samples (the FPS over them is deterministic)")
    weighting: Weighting = setting(Weighting.INVERSE_SQUARE, choices=Weighting, cli=False,
                                   help="multilateration weights: inverse_square weighs the equation of an anchor at distance "
                                        "d by 1/max(d, distance_floor)^2 (the inverse variance of d^2 under equal noise on d: "
                                        "nearer anchors count more); none weighs all anchors alike")
    distance_floor: float = setting(0.005, min=0, min_exclusive=True, cli=False,
                                    help="metres: distances below this weigh as much as this (inverse_square)")
    rcond: float = setting(1e-6, min=0, max=1, cli=False,
                           help="multilateration: directions in which the weighted anchor covariance has an eigenvalue below "
                                "rcond times its largest are left out (coplanar or collinear anchors; unitless)")
    iterations: int = setting(64, min=0, max=10000, help="IK iterations at most (Levenberg-Marquardt steps)")
    dq_clip: float = setting(0.5, min=0, min_exclusive=True, cli=False,
                             help="radians: the largest change of a joint, and of the root orientation, in one IK step")
    root_step_clip: float = setting(0.05, min=0, min_exclusive=True, cli=False,
                                    help="metres: the largest move of the root in one IK step")
    damping: float = setting(1e-3, min=0, cli=False, help="initial Levenberg-Marquardt damping, relative to the diagonal "
                             "of J^T J (unitless; adapted per grasp: /3 on a step that lowers the residual, x4 on one that does not)")
    tolerance: float = setting(1e-6, min=0, cli=False, help="metres: IK stops for a grasp once an accepted step moves no hand "
                               "point by more than this")

    def __post_init__(self):
        validate(self)


# ---------------------------------------------------------------------------------------------- hand cloud
@dataclass
class HandCloud:
    """The hand's D(R,O) point cloud: ``P`` points fixed on links.

    ``link`` (P,) link index, ``local`` (P, 3) / ``normal`` (P, 3) in the link frame, ``canonical``
    (P, 3) positions in the root frame at the canonical pose ``q_canonical`` (the hand's open pose),
    ``links`` (K,) the links that carry points (ascending; points are sorted by link)."""

    hand: str
    link: np.ndarray
    local: np.ndarray
    normal: np.ndarray
    canonical: np.ndarray
    q_canonical: np.ndarray
    links: np.ndarray

    def __len__(self) -> int:
        return int(len(self.link))

    def counts(self) -> dict[int, int]:
        """Points per link {link index: count}."""
        u, c = np.unique(self.link, return_counts=True)
        return dict(zip(u.tolist(), c.tolist()))

    def world(self, hand, root_pos, root_quat, q) -> np.ndarray:
        """World positions (N, P, 3) of the cloud's points for grasps (float64, NumPy FK)."""
        R, T = hand.fk_numpy(root_pos, root_quat, q)
        return np.einsum("npij,pj->npi", R[:, self.link], self.local) + T[:, self.link]


def _unit(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _geom_area(g) -> float:
    if g.kind == "sphere":
        return 4 * np.pi * g.size[0] ** 2
    if g.kind == "capsule":
        r, h = g.size[0], g.size[1]
        return 4 * np.pi * r * r + 4 * np.pi * r * h
    if g.kind == "box":
        x, y, z = g.size[:3]
        return 8 * (x * y + y * z + x * z)
    raise CordexError(f"geom of kind '{g.kind}'", "cannot sample its surface")


def _sample_geom(g, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uniform samples of a primitive's surface and their outward normals, link frame."""
    if g.kind == "sphere":
        u = _unit(rng, n)
        p, nrm = u * g.size[0], u
    elif g.kind == "capsule":
        r, h = float(g.size[0]), float(g.size[1])
        cyl = rng.random(n) < (4 * np.pi * r * h) / _geom_area(g)
        th, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(-h, h, n)
        u = _unit(rng, n)
        nrm = np.where(cyl[:, None], np.stack([np.cos(th), np.sin(th), np.zeros(n)], 1), u)
        p = np.where(cyl[:, None], np.stack([r * np.cos(th), r * np.sin(th), z], 1),
                     r * u + np.outer(np.where(u[:, 2] >= 0, h, -h), [0.0, 0.0, 1.0]))
    else:  # box: a face by area, then uniform on it
        e = np.asarray(g.size[:3], np.float64)
        areas = np.array([e[1] * e[2], e[0] * e[2], e[0] * e[1]])
        ax = rng.choice(3, size=n, p=areas / areas.sum())
        sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
        p = rng.uniform(-1, 1, (n, 3)) * e
        p[np.arange(n), ax] = sign * e[ax]
        nrm = np.zeros((n, 3))
        nrm[np.arange(n), ax] = sign
    R, t = g.pose.R, g.pose.p
    return p @ R.T + t, nrm @ R.T


def _noncollinear(x: np.ndarray) -> bool:
    if len(x) < 3:
        return False
    s = np.linalg.svd(x - x.mean(0), compute_uv=False)
    return bool(s[1] > 1e-6 * max(s[0], 1e-12))


def hand_cloud(hand, cfg: RecoveryConfig | None = None) -> HandCloud:
    """The D(R,O) hand cloud: ``cfg.num_points`` farthest-point samples of the surfaces of the
    links' collision primitives, posed at the hand's open pose (root at the origin). Every link with
    geometry (or, without geometry, with at least 3 non-collinear annotated points, which are then its
    candidates) first keeps ``cfg.min_link_points`` points of its own (FPS within the link), then one
    FPS over the whole hand continues from those. Deterministic for ``cfg.seed``."""
    cfg = cfg or RecoveryConfig()
    rng = np.random.default_rng(cfg.seed)
    name = f"hand '{hand.name}'"
    geoms: dict[int, list] = {}
    for g in hand.geoms:
        geoms.setdefault(int(g.link), []).append(g)
    area = {l: sum(_geom_area(g) for g in gs) for l, gs in geoms.items()}
    total = sum(area.values())
    pool = cfg.oversample * cfg.num_points
    cand_link, cand_pos, cand_nrm = [], [], []
    for l in range(hand.num_links):
        if l in geoms:
            n_l = max(int(np.ceil(pool * area[l] / total)), 8 * cfg.min_link_points)
            a = np.array([_geom_area(g) for g in geoms[l]])
            per = np.maximum(np.round(n_l * a / a.sum()).astype(int), 1)
            pts = [_sample_geom(g, int(k), rng) for g, k in zip(geoms[l], per)]
            p, nrm = np.concatenate([x[0] for x in pts]), np.concatenate([x[1] for x in pts])
        else:
            sel = hand.points.link == l
            if not _noncollinear(hand.points.pos[sel]):
                continue
            p, nrm = hand.points.pos[sel], hand.points.normal[sel]
        cand_link.append(np.full(len(p), l, np.int32))
        cand_pos.append(p)
        cand_nrm.append(nrm)
    if not cand_link:
        raise CordexError(name, "has no collision geometry and no link with 3 non-collinear annotated points: no D(R,O) cloud")
    link = np.concatenate(cand_link)
    local, nrm = np.concatenate(cand_pos), np.concatenate(cand_nrm)
    links = np.unique(link)
    if cfg.num_points < len(links) * cfg.min_link_points:
        raise CordexError(f"recovery.num_points {cfg.num_points}", f"{name} has {len(links)} links with geometry: "
                                                                   f"needs at least {len(links) * cfg.min_link_points} points")
    q0 = np.asarray(hand.open_pose, np.float64)[None]
    R, T = hand.fk_numpy(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), q0)
    world = np.einsum("pij,pj->pi", R[0][link], local) + T[0][link]
    chosen = []
    for l in links:
        idx = np.nonzero(link == l)[0]
        c = world[idx]
        start = int(np.argmax(np.linalg.norm(c - c.mean(0), axis=1)))
        pick = idx[farthest_point_sampling(c, cfg.min_link_points, start)]
        if not _noncollinear(world[pick]):
            raise CordexError(f"{name} link '{hand.links[l].name}'", "its surface samples are collinear: Kabsch is undefined")
        chosen.extend(pick.tolist())
    n = min(cfg.num_points, len(world))
    d = np.min(np.linalg.norm(world[:, None] - world[chosen][None], axis=2), axis=1)
    while len(chosen) < n:
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(world - world[i], axis=1))
    chosen = np.asarray(chosen)
    order = np.lexsort((np.arange(len(chosen)), link[chosen]))  # by link, then by pick order
    sel = chosen[order]
    return HandCloud(hand=hand.name, link=link[sel].astype(np.int32), local=local[sel], normal=nrm[sel], canonical=world[sel],
                     q_canonical=q0[0].copy(), links=links.astype(np.int32))


def hand_object_distances(cloud: HandCloud, hand, root_pos, root_quat, q, object_points) -> np.ndarray:
    """The D(R,O) matrix (N, P, M) of grasps: distance of every cloud point to every object point
    (object points (M, 3) or (N, M, 3), in the frame of the root poses), metres."""
    x = cloud.world(hand, root_pos, root_quat, q)
    o = np.asarray(object_points, np.float64)
    o = np.broadcast_to(o, (len(x),) + o.shape[-2:]) if o.ndim == 2 else o
    return np.linalg.norm(x[:, :, None] - o[:, None], axis=-1)


# ---------------------------------------------------------------------------------------------- multilateration
def _tensor(x, dtype, device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(dtype=dtype, device=device)
    return torch.as_tensor(np.asarray(x, np.float64), dtype=dtype, device=device)


def multilaterate(anchors: torch.Tensor, D: torch.Tensor, weighting: str = "inverse_square", distance_floor: float = 0.005,
                  rcond: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions (B, P, 3) of points from their distances ``D`` (B, P, M) to anchors (M, 3) or (B, M, 3).

    Each point's range equations ``|x - o_j|^2 = d_j^2`` minus their weighted mean are linear in x:
    ``2 (o_j - o_w) . x = |o_j|^2 - d_j^2 - mean_w(|o|^2 - d^2)``, with ``o_w`` the weighted anchor mean.
    Their weighted least-squares solution is ``C x' = 1/2 sum_j w_j (o_j - o_w) (|o_j|^2 - d_j^2)``
    with ``C`` the weighted anchor covariance (3 x 3 per point), in coordinates centred on the anchors'
    centroid; all weighted sums are one matrix product of the weights with per-anchor moments. Exact
    for exact distances. Use float64 (the default of :class:`GraspRecovery`): ``C`` is a difference of
    second moments, which float32 resolves to only ~1e-7 of the object's extent squared.

    Conditioning: ``C``'s eigenvalues are the anchors' weighted spread squared along its axes, so a
    position is as well determined as the anchors spread around it; it is solved with a symmetric
    pseudo-inverse that drops eigenvalues below ``rcond`` times the largest. For coplanar (collinear)
    anchors the component normal to their plane (line) is then not recovered: it is set to the
    anchors' weighted mean (the range equations hold for both mirror images there). The second
    return value is the ratio of the smallest to the largest eigenvalue of ``C`` per point (B, P): 0
    for degenerate layouts, about (thickness / extent)^2 for flat objects.

    ``weighting``: "inverse_square" weighs anchor j by ``1 / max(d_j, distance_floor)^2``: with equal
    noise on every distance, the noise of ``d_j^2`` grows as ``d_j``, so this is the inverse variance
    of each equation, and near anchors (those a predicted D(R,O) gets best) count most; "none" weighs
    all alike (one pseudo-inverse for all points)."""
    if anchors.ndim == 2:
        anchors = anchors[None]
    g = anchors.mean(-2, keepdim=True)
    o = (anchors - g).expand(D.shape[0], -1, -1)  # (B, M, 3), centred on the anchors' centroid
    oo = (o * o).sum(-1, keepdim=True)
    # per anchor: 1, o, o o^T, |o|^2 o, |o|^2; the weighted sums of all are one matrix product
    F = torch.cat([torch.ones_like(oo), o, (o[..., :, None] * o[..., None, :]).flatten(-2), oo * o, oo], -1)  # (B, M, 17)
    if str(weighting) == Weighting.NONE.value:
        w = torch.ones_like(D[:, :1])  # (B, 1, M): one system for all points
    else:
        w = D.clamp_min(distance_floor).square().reciprocal()
    S = w @ F  # (B, P or 1, 17)
    T = (w * D * D) @ F[..., :4]  # sum w d^2, sum w d^2 o
    sw = S[..., :1]
    ob = S[..., 1:4] / sw  # weighted anchor mean
    C = (S[..., 4:13] / sw).unflatten(-1, (3, 3)) - ob[..., :, None] * ob[..., None, :]  # weighted covariance
    swc = S[..., 16:17] - T[..., :1]  # sum_j w_j c_j, c_j = |o_j|^2 - d_j^2
    r = 0.5 * ((S[..., 13:16] - T[..., 1:4]) - ob * swc) / sw
    ob, C = ob.expand_as(r), C.expand(r.shape + (3,))
    ev, V = torch.linalg.eigh(C)
    keep = ev > rcond * ev[..., -1:].clamp_min(1e-300)
    inv = torch.where(keep, 1.0 / ev.clamp_min(1e-300), torch.zeros_like(ev))
    # pinv(C) r, then the dropped directions set to the weighted anchor mean's component
    y = torch.einsum("bpij,bpj->bpi", V, inv * torch.einsum("bpji,bpj->bpi", V, r))
    drop = torch.einsum("bpij,bpj->bpi", V, (~keep) * torch.einsum("bpji,bpj->bpi", V, ob))
    x = g + y + drop
    cond = (ev[..., 0] / ev[..., -1].clamp_min(1e-300)).clamp_min(0.0)
    return x, cond


# ---------------------------------------------------------------------------------------------- Kabsch
def kabsch(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The rigid transform (R (..., 3, 3), t (..., 3)) minimising ``sum_k w_k |R src_k + t - dst_k|^2``
    (Kabsch / Umeyama without scale), batched over leading axes: ``src``, ``dst`` (..., K, 3)
    (broadcast), ``weights`` (..., K) >= 0 (zero for padding). A proper rotation always (det +1: the
    reflection that an SVD of a noisy or planar correlation may give is flipped on its weakest axis)."""
    src, dst = torch.broadcast_tensors(src, dst)
    if weights is None:
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    w = weights / weights.sum(-1, keepdim=True).clamp_min(1e-300)
    cs = (w[..., None] * src).sum(-2)
    cd = (w[..., None] * dst).sum(-2)
    H = torch.einsum("...k,...ki,...kj->...ij", w, src - cs[..., None, :], dst - cd[..., None, :])
    U, _, Vh = torch.linalg.svd(H)
    d = torch.sign(torch.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    S = torch.ones(H.shape[:-1], dtype=H.dtype, device=H.device)
    S[..., 2] = d
    R = Vh.transpose(-1, -2) @ (S[..., None] * U.transpose(-1, -2))
    return R, cd - torch.einsum("...ij,...j->...i", R, cs)


def _link_table(cloud: HandCloud):
    """(K, n_max) point indices of each of the cloud's links and their mask."""
    groups = [np.nonzero(cloud.link == l)[0] for l in cloud.links]
    nmax = max(len(g) for g in groups)
    idx = np.zeros((len(groups), nmax), np.int64)
    mask = np.zeros((len(groups), nmax))
    for k, g in enumerate(groups):
        idx[k, :len(g)], mask[k, :len(g)] = g, 1.0
        idx[k, len(g):] = g[0]
    return idx, mask


def link_transforms(cloud: HandCloud, x: torch.Tensor, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-link Kabsch: world rotations (B, K, 3, 3) and positions (B, K, 3) of the cloud's links
    (``cloud.links`` order) from point positions ``x`` (B, P, 3), optionally weighted (B, P)."""
    idx, mask = _link_table(cloud)
    it = torch.as_tensor(idx, device=x.device)
    m = torch.as_tensor(mask, dtype=x.dtype, device=x.device)
    src = torch.as_tensor(cloud.local, dtype=x.dtype, device=x.device)[it]  # (K, n, 3)
    dst = x[:, it]  # (B, K, n, 3)
    w = m[None] if weights is None else weights[:, it] * m[None]
    return kabsch(src[None], dst, w.expand(dst.shape[:-1]))


# ---------------------------------------------------------------------------------------------- IK
class _Jacobian:
    """Tables for the analytic Jacobian of link-fixed points w.r.t. the actuated DoF and root."""

    def __init__(self, hand, dtype, device):
        L, dof = hand.num_links, hand.dof
        anc = np.zeros((L, L))
        for l in range(L):
            k = l
            while k >= 0:
                if hand.link_joint[k] >= 0:
                    anc[l, k] = 1.0
                k = hand.link_parent[k]
        Mk = np.zeros((L, dof))
        prism = np.zeros(L)
        post_inv = np.tile(np.eye(4), (L, 1, 1))
        axis = np.zeros((L, 3))
        for k, lk in enumerate(hand.links):
            j = hand.link_joint[k]
            if j < 0:
                continue
            Mk[k, hand.joint_src[j]] = hand.joint_mult[j]
            prism[k] = float(hand.joints[j].type == "prismatic")
            post_inv[k] = np.linalg.inv(lk.post.matrix())
            axis[k] = lk.axis
        t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
        self.G = t(anc[:, :, None] * Mk[None])  # (L, L, dof): d(link l) / d(joint of link k) per DoF
        self.prism, self.post_inv, self.axis = t(prism), t(post_inv), t(axis)

    def twists(self, mats: torch.Tensor, root_pos: torch.Tensor) -> torch.Tensor:
        """(B, L, 6, dof + 6): for each link and variable the twist (angular; linear at the world
        origin) that moves the link, so that a point ``x`` on the link moves by ``w x x + v``.
        Variables: the actuated DoF, the root translation, a world-frame rotation vector about the root."""
        B, L = mats.shape[:2]
        Tj = mats @ self.post_inv  # joint frames (B, L, 4, 4)
        a = torch.einsum("blij,lj->bli", Tj[..., :3, :3], self.axis)
        c = Tj[..., :3, 3]
        rev = (1.0 - self.prism)[:, None]
        w = torch.einsum("lkd,bki->blid", self.G, a * rev)
        v = torch.einsum("lkd,bki->blid", self.G, torch.cross(c, a, dim=-1) * rev + a * self.prism[:, None])
        eye = torch.eye(3, dtype=mats.dtype, device=mats.device)
        # root rotation k about the root: e_k x (x - t) = e_k x x + t x e_k
        tx = torch.cross(root_pos[:, :, None].expand(B, 3, 3), eye.expand(B, 3, 3), dim=1)  # column k: t x e_k
        root = torch.cat([torch.cat([torch.zeros_like(eye).expand(B, 3, 3), eye.expand(B, 3, 3)], -1),
                          torch.cat([eye.expand(B, 3, 3), tx], -1)], -2)  # (B, 6, 6): rows angular, linear
        return torch.cat([torch.cat([w, v], -2), root[:, None].expand(B, L, 6, 6)], -1)

    def point_jacobian(self, mats: torch.Tensor, x: torch.Tensor, link: torch.Tensor, root_pos: torch.Tensor) -> torch.Tensor:
        """J (B, P, 3, dof + 6) of points ``x`` (B, P, 3) fixed on links ``link`` (P,)."""
        tw = self.twists(mats, root_pos)[:, link]  # (B, P, 6, V)
        return torch.cross(tw[:, :, :3], x[..., None].expand_as(tw[:, :, :3]), dim=2) + tw[:, :, 3:]

    def normal_equations(self, mats, x, r, onehot, root_pos) -> tuple[torch.Tensor, torch.Tensor]:
        """J^T J (B, V, V) and J^T r (B, V) of the point residuals ``r`` (B, P, 3) at ``x``, from
        per-link moments of the points (no per-point Jacobian): with S_p = [-[x_p]x, I], J_p = S_p T_l
        and sum_p J_p^T J_p = T_l^T (sum_p S_p^T S_p) T_l."""
        B, L = mats.shape[:2]
        n = onehot.sum(0)  # (L,)
        sx = torch.einsum("pl,bpi->bli", onehot, x)
        sxx = torch.einsum("pl,bpi,bpj->blij", onehot, x, x)
        eye = torch.eye(3, dtype=x.dtype, device=x.device)
        sq = torch.diagonal(sxx, dim1=-2, dim2=-1).sum(-1)
        M = torch.zeros(B, L, 6, 6, dtype=x.dtype, device=x.device)
        M[..., :3, :3] = sq[..., None, None] * eye - sxx
        M[..., :3, 3:] = _skew(sx)
        M[..., 3:, :3] = -_skew(sx)
        M[..., 3:, 3:] = n[:, None, None] * eye
        wr = torch.cat([torch.einsum("pl,bpi->bli", onehot, torch.cross(x, r, dim=-1)), torch.einsum("pl,bpi->bli", onehot, r)], -1)
        tw = self.twists(mats, root_pos)
        H = torch.einsum("blav,blac,blcw->bvw", tw, M, tw)
        g = torch.einsum("blav,bla->bv", tw, wr)
        return H, g


def _skew(v: torch.Tensor) -> torch.Tensor:
    """[v]x (..., 3, 3): [v]x u = v x u."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v.unbind(-1)
    return torch.stack([torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2)


def _points(mats: torch.Tensor, local: torch.Tensor, link: torch.Tensor) -> torch.Tensor:
    M = mats[:, link]
    return torch.einsum("bpij,pj->bpi", M[..., :3, :3], local) + M[..., :3, 3]


def solve_ik(fk: TorchHandFK, cloud: HandCloud, R_link: torch.Tensor, t_link: torch.Tensor, cfg: RecoveryConfig | None = None,
             q_init: torch.Tensor | None = None) -> dict:
    """Root poses and actuated joints that put every cloud point where its link's target transform
    (``R_link`` (B, K, 3, 3), ``t_link`` (B, K, 3), ``cloud.links`` order) puts it.

    The residual is that of the link's own points (so each link counts by its points, its position and
    orientation both); Levenberg-Marquardt on the actuated DoF (mimic joints follow, see
    :class:`~cordex_warp.hands.model.HandModel`), the root position and a rotation vector of the root,
    with the analytic Jacobian (its normal equations from per-link point moments); joint steps clipped
    to ``cfg.dq_clip``, root steps to ``cfg.dq_clip`` (rotation) and ``cfg.root_step_clip``; a joint at
    a limit that the gradient pushes outwards is held there for the step and every step is projected
    onto the limits; at most ``cfg.iterations`` steps, only the grasps still moving are computed. The
    root starts at the pose the first cloud link's target (the palm's) implies at ``q_init`` (default
    the cloud's canonical pose, the open pose).

    Returns tensors ``root_pos`` (B, 3), ``root_quat`` (B, 4, w >= 0), ``q`` (B, dof), ``residual``
    and ``residual_initial`` (B,) mean point distance to the targets (m), ``iterations`` (B,)."""
    cfg = cfg or RecoveryConfig()
    hand, dt, dev = fk.hand, fk.dtype, fk.device
    B, dof = R_link.shape[0], hand.dof
    kof = {int(l): k for k, l in enumerate(cloud.links)}
    link = torch.as_tensor(cloud.link, dtype=torch.long, device=dev)
    klink = torch.as_tensor([kof[int(l)] for l in cloud.link], dtype=torch.long, device=dev)
    local = torch.as_tensor(cloud.local, dtype=dt, device=dev)
    y = torch.einsum("bpij,pj->bpi", R_link[:, klink], local) + t_link[:, klink]
    lo = torch.as_tensor(hand.lower, dtype=dt, device=dev)
    hi = torch.as_tensor(hand.upper, dtype=dt, device=dev)
    if q_init is None:
        q = torch.as_tensor(cloud.q_canonical, dtype=dt, device=dev).expand(B, dof).clone()
    else:
        q = q_init.to(dtype=dt, device=dev).expand(B, dof).clone()
    q = torch.minimum(torch.maximum(q, lo), hi)
    # root from the first link's target: T_root = T_link * X_link(q)^-1
    ident = torch.tensor([1.0, 0, 0, 0], dtype=dt, device=dev).expand(B, 4)
    X = fk.link_stack(torch.zeros(B, 3, dtype=dt, device=dev), ident, q)[:, int(cloud.links[0])]
    R0 = R_link[:, 0] @ X[:, :3, :3].transpose(-1, -2)
    t0 = t_link[:, 0] - torch.einsum("bij,bj->bi", R0, X[:, :3, 3])
    root_pos, root_quat = t0.clone(), _mat_to_quat(R0)
    jac = _Jacobian(hand, dt, dev)
    onehot = torch.nn.functional.one_hot(link, hand.num_links).to(dt)  # (P, L)

    def evaluate(rp, rq, qq, yy):
        mats = fk.link_stack(rp, rq, qq)
        x = _points(mats, local, link)
        return mats, x, ((x - yy) ** 2).sum(-1).mean(-1)

    mats, x, cost = evaluate(root_pos, root_quat, q, y)
    res0 = (x - y).norm(dim=-1).mean(-1)
    lam = torch.full((B,), float(cfg.damping), dtype=dt, device=dev)
    active = torch.ones(B, dtype=torch.bool, device=dev)
    iters = torch.zeros(B, dtype=torch.long, device=dev)
    eye = torch.eye(dof + 6, dtype=dt, device=dev)
    for _ in range(cfg.iterations):
        a = torch.nonzero(active)[:, 0]  # only the grasps still moving
        if not len(a):
            break
        qa, rpa, rqa, xa, ya, la = q[a], root_pos[a], root_quat[a], x[a], y[a], lam[a]
        H, g = jac.normal_equations(mats[a], xa, xa - ya, onehot, rpa)
        dH = torch.diagonal(H, dim1=-2, dim2=-1).clamp_min(1e-12)
        A = H + la[:, None, None] * torch.diag_embed(dH) + 1e-12 * eye
        # joints at a limit that the gradient pushes outwards are held there (projected Gauss-Newton)
        held = ((qa <= lo) & (g[:, :dof] > 0)) | ((qa >= hi) & (g[:, :dof] < 0))
        free = torch.cat([~held, torch.ones_like(held[:, :6])], 1).to(dt)
        A = A * free[:, :, None] * free[:, None, :] + torch.diag_embed(1.0 - free)
        step = -torch.linalg.solve(A, (g * free)[..., None])[..., 0]
        dq = step[:, :dof].clamp(-cfg.dq_clip, cfg.dq_clip)
        dp = step[:, dof:dof + 3]
        dp = dp * (cfg.root_step_clip / dp.norm(dim=-1, keepdim=True).clamp_min(cfg.root_step_clip))
        dw = step[:, dof + 3:]
        dw = dw * (cfg.dq_clip / dw.norm(dim=-1, keepdim=True).clamp_min(cfg.dq_clip))
        q_new = torch.minimum(torch.maximum(qa + dq, lo), hi)
        rp_new = rpa + dp
        rq_new = quat_wxyz_mul(rotvec_to_quat_wxyz(dw), rqa)
        rq_new = rq_new / rq_new.norm(dim=-1, keepdim=True)
        mats_new, x_new, cost_new = evaluate(rp_new, rq_new, q_new, ya)
        ok = cost_new < cost[a]
        moved = (x_new - xa).norm(dim=-1).amax(-1)
        iters[a] += 1
        o = a[ok]
        q[o], root_pos[o], root_quat[o], mats[o], x[o], cost[o] = q_new[ok], rp_new[ok], rq_new[ok], mats_new[ok], x_new[ok], cost_new[ok]
        lam[a] = torch.where(ok, (la / 3).clamp_min(1e-9), la * 4)
        # converged: an accepted, not heavily damped step that barely moved the hand; stuck: no descent left
        active[a] = ~(ok & (moved < cfg.tolerance) & (la <= 1.0)) & (lam[a] < 1e10)
    res = (x - y).norm(dim=-1).mean(-1)
    root_quat = root_quat * torch.where(root_quat[:, :1] < 0, -1.0, 1.0)
    return {"root_pos": root_pos, "root_quat": root_quat, "q": q, "residual": res, "residual_initial": res0, "iterations": iters}


def _mat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) quaternions (B, 4) of rotation matrices (B, 3, 3) (NumPy's batched Shepperd)."""
    from cordex_warp.transforms import mat_to_quat

    return torch.as_tensor(mat_to_quat(R.detach().cpu().numpy().astype(np.float64)), dtype=R.dtype, device=R.device)


# ---------------------------------------------------------------------------------------------- recovery
def _check_inputs(cloud: HandCloud, object_points, D, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    try:
        o = _tensor(object_points, dtype, device)
    except (TypeError, ValueError) as e:
        raise CordexError("object_points", f"not an array of numbers ({e})") from None
    try:
        d = _tensor(D, dtype, device)
    except (TypeError, ValueError) as e:
        raise CordexError("distance matrix D", f"not an array of numbers ({e})") from None
    if o.ndim not in (2, 3) or o.shape[-1] != 3 or o.shape[-2] < 4:
        raise CordexError("object_points", f"need (M, 3) or (B, M, 3) anchor points with M >= 4, got shape {tuple(o.shape)}")
    if not bool(torch.isfinite(o).all()):
        raise CordexError("object_points", "non-finite values")
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3:
        raise CordexError("distance matrix D", f"need shape (B, P, M), got {tuple(d.shape)}")
    if d.shape[1] != len(cloud):
        raise CordexError("distance matrix D", f"has {d.shape[1]} hand points, the D(R,O) cloud of hand '{cloud.hand}' has {len(cloud)}")
    if d.shape[2] != o.shape[-2]:
        raise CordexError("distance matrix D", f"has {d.shape[2]} object points, object_points has {o.shape[-2]}")
    if o.ndim == 3 and o.shape[0] != d.shape[0]:
        raise CordexError("object_points", f"has {o.shape[0]} point clouds for {d.shape[0]} distance matrices")
    if d.shape[0] == 0:
        raise CordexError("distance matrix D", "holds no grasps")
    fin = torch.isfinite(d.sum((1, 2)))  # NaN and inf carry into the sum (one pass, no mask)
    if not bool(fin.all()):
        bad = torch.nonzero(~fin)[:, 0][:5].tolist()
        raise CordexError("distance matrix D", f"non-finite values in grasp(s) {bad}")
    neg = d.flatten(1).amin(1) < 0
    if bool(neg.any()):
        bad = torch.nonzero(neg)[:, 0][:5].tolist()
        raise CordexError("distance matrix D", f"negative distances in grasp(s) {bad}")
    return o, d


class GraspRecovery:
    """Grasp recovery for one hand: its D(R,O) cloud (:func:`hand_cloud`) and torch FK, built once.

    >>> rec = GraspRecovery(load_hand("inspire"))
    >>> out = rec(object_points, D)          # D: (B, len(rec.cloud), M)
    """

    def __init__(self, hand, cfg: RecoveryConfig | None = None, device="cpu", dtype=torch.float64, cloud: HandCloud | None = None):
        self.hand, self.cfg = hand, cfg or RecoveryConfig()
        if cloud is not None and cloud.hand != hand.name:
            raise CordexError("hand cloud", f"is of hand '{cloud.hand}', not '{hand.name}'")
        self.cloud = cloud if cloud is not None else hand_cloud(hand, self.cfg)  # a trained model's cloud, or one sampled now
        self.fk = TorchHandFK(hand, device=device, dtype=dtype)

    def __call__(self, object_points, D, q_init=None) -> dict:
        """Grasps from distance matrices ``D`` (B, P, M) to ``object_points`` (M, 3) or (B, M, 3).

        Returns NumPy arrays: ``root_pos`` (B, 3), ``root_quat`` (B, 4) (w, x, y, z), ``q`` (B, dof)
        within the limits; ``residual_mm`` (B,) mean distance of the hand points to their per-link
        Kabsch targets after IK (``residual_initial_mm`` at the start), ``fit_mm`` (B,) the mean
        distance of the multilaterated points to their Kabsch targets (how rigid the prediction is per
        link), ``distance_residual_mm`` (B,) mean |D - D(recovered grasp)|, ``conditioning`` (B,) the
        worst multilateration conditioning of the grasp's points (see :func:`multilaterate`),
        ``iterations`` (B,), ``points`` (B, P, 3) the multilaterated points, ``seconds``."""
        t0 = time.perf_counter()
        cfg, dt, dev = self.cfg, self.fk.dtype, self.fk.device
        o, d = _check_inputs(self.cloud, object_points, D, dt, dev)
        qi = None if q_init is None else _tensor(self.hand.clamp(q_init), dt, dev)
        with torch.no_grad():
            x, cond = multilaterate(o, d, cfg.weighting.value, cfg.distance_floor, cfg.rcond)
            R, t = link_transforms(self.cloud, x)
            ik = solve_ik(self.fk, self.cloud, R, t, cfg, qi)
            klink = torch.as_tensor([list(self.cloud.links).index(l) for l in self.cloud.link], device=dev)
            local = torch.as_tensor(self.cloud.local, dtype=dt, device=dev)
            y = torch.einsum("bpij,pj->bpi", R[:, klink], local) + t[:, klink]
            fit = (x - y).norm(dim=-1).mean(-1)
            mats = self.fk.link_stack(ik["root_pos"], ik["root_quat"], ik["q"])
            xr = _points(mats, local, torch.as_tensor(self.cloud.link, dtype=torch.long, device=dev))
            oo = o if o.ndim == 3 else o[None].expand(xr.shape[0], -1, -1)
            dres = (torch.cdist(xr, oo) - d).abs().mean((-1, -2))
        n = lambda v: v.detach().cpu().numpy()  # noqa: E731
        q = np.clip(n(ik["q"]).astype(np.float64), self.hand.lower, self.hand.upper)
        return {"root_pos": n(ik["root_pos"]).astype(np.float64), "root_quat": n(ik["root_quat"]).astype(np.float64), "q": q,
                "residual_mm": n(ik["residual"]) * 1000, "residual_initial_mm": n(ik["residual_initial"]) * 1000,
                "fit_mm": n(fit) * 1000, "distance_residual_mm": n(dres) * 1000, "conditioning": n(cond.amin(-1)),
                "iterations": n(ik["iterations"]).astype(np.int64), "points": n(x).astype(np.float64),
                "seconds": time.perf_counter() - t0}


def recover_grasps(hand, object_points, D, cfg: RecoveryConfig | None = None, device="cpu", q_init=None) -> dict:
    """Grasps of ``hand`` from D(R,O) distance matrices ``D`` (B, P, M) between its D(R,O) cloud
    (:func:`hand_cloud` with ``cfg``) and ``object_points`` (M, 3) or (B, M, 3); see
    :meth:`GraspRecovery.__call__` for what it returns. Build a :class:`GraspRecovery` to recover many
    batches (the cloud and FK are then made once)."""
    return GraspRecovery(hand, cfg, device)(object_points, D, q_init)


# ---------------------------------------------------------------------------------------------- grasp sets
def recovered_grasp_set(hand, result: dict, object_path: str, cfg: RecoveryConfig | None = None, asset=None):
    """A :class:`~cordex_warp.grasps.GraspSet` of recovered grasps (``result`` of :func:`recover_grasps`,
    poses in the object frame) on the object of the cordex object USD ``object_path``: the object's
    id and name are the asset's name, its SHA-256 that of the file (so ``cordex verify`` checks that
    it verifies the object the grasps were made for).

    Per finger, ``hand_point`` is its contact candidate nearest to the object surface and
    ``contact_distance`` that candidate's distance to it; ``penetration`` is the deepest of the hand's
    annotated points inside the object (a point-sampled estimate); no targets (``object_candidate``
    -1, ``target_distance`` NaN). The one energy term ``recovery_residual`` (and ``energy``) is the
    IK residual in metres, ``energy_initial`` the residual at the Kabsch start."""
    import os

    import trimesh

    from cordex_warp.grasps import pose_grasp_set
    from cordex_warp.npz_io import sha256_file
    from cordex_warp.scenes.object_usd import read_object_usd

    cfg = cfg or RecoveryConfig()
    if not os.path.isfile(object_path):
        raise CordexError(object_path, "no such object file")
    asset = asset if asset is not None else read_object_usd(object_path)
    try:
        rp = np.asarray(result["root_pos"], np.float64)
        rq = np.asarray(result["root_quat"], np.float64)
    except KeyError as e:
        raise CordexError("recovery result", f"missing '{e.args[0]}'") from None
    q = hand.check_q(result.get("q"), "recovery result q")
    n = len(q)
    if rp.shape != (n, 3) or rq.shape != (n, 4):
        raise CordexError("recovery result", f"root_pos {rp.shape} and root_quat {rq.shape} do not fit {n} grasps")
    pts, _ = hand.points_numpy(rp, rq, q)  # (N, P, 3)
    mesh = trimesh.Trimesh(np.asarray(asset.vertices), np.asarray(asset.faces), process=False)
    pq = trimesh.proximity.ProximityQuery(mesh)
    flat = pts.reshape(-1, 3)
    sd = pq.signed_distance(flat).reshape(n, -1)  # positive inside
    dist = np.abs(sd)
    F = len(hand.fingers)
    ps = hand.points
    sl = hand.point_slices["contact"]
    hand_point = np.zeros((n, F), np.int32)
    contact = np.full((n, F), np.nan)
    for f in range(F):
        cand = np.arange(sl.start, sl.stop)[ps.finger[sl] == f]
        if not len(cand):
            cand = np.array([hand.point_slices["fingertip"].start + f])
        best = np.argmin(dist[:, cand], axis=1)
        hand_point[:, f] = cand[best]
        contact[:, f] = dist[np.arange(n), cand[best]]
    res = np.asarray(result.get("residual_mm", np.zeros(n)), np.float64).reshape(n) / 1000
    res0 = np.asarray(result.get("residual_initial_mm", res * 1000), np.float64).reshape(n) / 1000
    path = os.path.abspath(object_path)
    gs = pose_grasp_set(hand, rp, rq, q, [{"id": asset.name, "name": asset.name, "path": path, "sha256": sha256_file(path)}],
                        terms=["recovery_residual"], stage="recovery", config=to_dict(cfg))
    gs.arrays.update(hand_point=hand_point, terms=res[:, None], energy=res, energy_initial=res0, contact_distance=contact,
                     penetration=np.maximum(sd.max(1), 0.0))
    return gs


def write_recovered_grasps(path: str, hand, result: dict, object_path: str, cfg: RecoveryConfig | None = None, asset=None):
    """Write :func:`recovered_grasp_set` to ``path`` (a ``.npz`` grasp set ``cordex verify`` reads); returns it."""
    from cordex_warp.errors import check_output

    check_output(path, "file", (".npz",), inputs=(object_path,))
    gs = recovered_grasp_set(hand, result, object_path, cfg, asset)
    gs.save(path)
    return gs


__all__ = ["RecoveryConfig", "Weighting", "HandCloud", "hand_cloud", "hand_object_distances", "multilaterate", "kabsch",
           "link_transforms", "solve_ik", "GraspRecovery", "recover_grasps", "recovered_grasp_set", "write_recovered_grasps"]
