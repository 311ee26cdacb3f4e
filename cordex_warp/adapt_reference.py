"""Plain torch reference of the grasp energy in :mod:`cordex_warp.kernels.losses`.

Same inputs, same definitions, no Warp: FK link by link in torch, closest points on the mesh by brute force
over all triangles (Ericson's closest-point-on-triangle; the face is chosen without gradient,
then the distance to it is recomputed with gradient), inside/outside by the exact winding number.
Used by the tests (values and gradients) and by ``benchmarks/bench_adapt.py`` (speed).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .kernels.losses import GEOM_CAPSULE, GEOM_CYLINDER, GEOM_KINDS, GEOM_SPHERE, TERMS, palm_point, palm_points
from .training.kinematics import quat_wxyz_to_matrix


def _safe_div(a, b):
    return a / torch.where(b.abs() < 1e-20, torch.full_like(b, 1e-20), b)


def closest_point_on_triangles(p, a, b, c):
    """Closest points (broadcast over leading dims) of points p on triangles (a, b, c)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    vc, vb, va = d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4
    denom = va + vb + vc
    res = a + ab * _safe_div(vb, denom)[..., None] + ac * _safe_div(vc, denom)[..., None]
    cond = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    res = torch.where(cond[..., None], b + (c - b) * _safe_div(d4 - d3, (d4 - d3) + (d5 - d6))[..., None], res)
    cond = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    res = torch.where(cond[..., None], a + ac * _safe_div(d2, d2 - d6)[..., None], res)
    cond = (d6 >= 0) & (d5 <= d6)
    res = torch.where(cond[..., None], c.expand_as(res), res)
    cond = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    res = torch.where(cond[..., None], a + ab * _safe_div(d1, d1 - d3)[..., None], res)
    cond = (d3 >= 0) & (d4 <= d3)
    res = torch.where(cond[..., None], b.expand_as(res), res)
    cond = (d1 <= 0) & (d2 <= 0)
    res = torch.where(cond[..., None], a.expand_as(res), res)
    return res


class TorchMesh:
    def __init__(self, vertices, faces, device, dtype, chunk: int = 8192):
        v = torch.as_tensor(np.asarray(vertices), dtype=dtype, device=device)
        f = torch.as_tensor(np.asarray(faces), dtype=torch.long, device=device)
        self.a, self.b, self.c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        self.chunk = chunk

    def _nearest_face(self, p):
        with torch.no_grad():
            out = []
            for s in range(0, p.shape[0], self.chunk):
                q = p[s: s + self.chunk, None, :]
                cp = closest_point_on_triangles(q, self.a[None], self.b[None], self.c[None])
                out.append(((cp - q) ** 2).sum(-1).argmin(1))
            return torch.cat(out)

    def distance(self, p):
        """Unsigned distance (M,) of points (M, 3) to the surface, differentiable in p."""
        i = self._nearest_face(p)
        cp = closest_point_on_triangles(p, self.a[i], self.b[i], self.c[i])
        return torch.sqrt(((p - cp) ** 2).sum(-1) + 1e-12)

    def winding_number(self, p):
        with torch.no_grad():
            out = []
            for s in range(0, p.shape[0], self.chunk):
                q = p[s: s + self.chunk, None, :]
                A, B, C = self.a[None] - q, self.b[None] - q, self.c[None] - q
                la, lb, lc = A.norm(dim=-1), B.norm(dim=-1), C.norm(dim=-1)
                det = (A * torch.cross(B, C, dim=-1)).sum(-1)
                den = la * lb * lc + (A * B).sum(-1) * lc + (A * C).sum(-1) * lb + (B * C).sum(-1) * la
                out.append((2 * torch.atan2(det, den)).sum(1) / (4 * math.pi))
            return torch.cat(out)

    def signed_distance(self, p):
        sign = torch.where(self.winding_number(p) > 0.5, -1.0, 1.0).to(p.dtype)
        return sign * self.distance(p)


def _axis_angle(axis, angle):
    """(N, 3, 3) rotations about a fixed unit axis (3,) by angles (N,)."""
    K = torch.zeros(3, 3, dtype=angle.dtype, device=angle.device)
    K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -axis[2], axis[1], axis[2], -axis[0], -axis[1], axis[0]
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    return torch.eye(3, dtype=angle.dtype, device=angle.device) + s * K + (1 - c) * (K @ K)


class TorchFK:
    """Forward kinematics in plain torch, link by link (the same recursion as HandModel.fk_numpy)."""

    def __init__(self, hand, device, dtype):
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=dtype, device=device)  # noqa: E731
        self.hand = hand
        self.links = []
        for i, l in enumerate(hand.links[1:], start=1):
            j = hand.link_joint[i]
            kind = "fixed" if j < 0 else hand.joints[j].type
            self.links.append((l.parent, kind, j, t(l.origin.R), t(l.origin.p), t(l.axis), t(l.post.R), t(l.post.p)))
        self.src = torch.as_tensor(hand.joint_src, dtype=torch.long, device=device)
        self.mult, self.off = t(hand.joint_mult), t(hand.joint_offset)
        pts = hand.points
        self.point_link = torch.as_tensor(pts.link, dtype=torch.long, device=device)
        self.point_pos, self.point_normal = t(pts.pos), t(pts.normal)

    def links_world(self, root_pos, root_quat, q):
        """World rotations (N, L, 3, 3) and positions (N, L, 3); root_quat (w, x, y, z)."""
        qf = q[:, self.src] * self.mult + self.off
        Rs, Ps = [quat_wxyz_to_matrix(root_quat)], [root_pos]
        for parent, kind, j, Ro, po, axis, Rp, pp in self.links:
            if kind == "revolute":
                Rj = _axis_angle(axis, qf[:, j])
                pj = torch.zeros_like(root_pos)
            elif kind == "prismatic":
                Rj = torch.eye(3, dtype=q.dtype, device=q.device).expand(q.shape[0], 3, 3)
                pj = qf[:, j, None] * axis
            else:
                Rj = torch.eye(3, dtype=q.dtype, device=q.device).expand(q.shape[0], 3, 3)
                pj = torch.zeros_like(root_pos)
            R_loc = Ro @ Rj @ Rp
            p_loc = po + (Ro @ (pj + (Rj @ pp[:, None])[..., 0])[..., None])[..., 0]
            Rs.append(Rs[parent] @ R_loc)
            Ps.append(Ps[parent] + (Rs[parent] @ p_loc[..., None])[..., 0])
        return torch.stack(Rs, 1), torch.stack(Ps, 1)

    def points(self, R, P):
        Rl, Pl = R[:, self.point_link], P[:, self.point_link]
        return (Rl @ self.point_pos[..., None])[..., 0] + Pl, (Rl @ self.point_normal[..., None])[..., 0]


class TorchEnergy:
    """The grasp energy in torch. Build from the same host data as the Warp EnergyModel."""

    def __init__(self, hand, vertices, faces, samples, cand_pos, cand_normal, weights: dict, alpha: float,
                 device="cpu", dtype=torch.float64, cand_weight=None, palm_weight: float = 1.0, fc_length: float = 0.05,
                 pre_fraction: float = 0.25, touch_start=None, touch_idx=None, cand_scale=None, squeeze_contact: float = 0.005,
                 squeeze_floor: float = 0.001):
        self.hand, self.device, self.dtype = hand, torch.device(device), dtype
        self.fk = TorchFK(hand, self.device, dtype)
        self.meshes = [TorchMesh(v, f, self.device, dtype) for v, f in zip(vertices, faces)]
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=dtype, device=self.device)  # noqa: E731
        self.samples = t(samples)  # (O, S, 3)
        self.cand_pos, self.cand_normal = t(cand_pos), t(cand_normal)
        self.cand_weight = t(np.ones(np.shape(cand_pos)[:2]) if cand_weight is None else cand_weight)  # (O, F)
        self.cand_scale = t(np.zeros(np.shape(cand_pos)[:2]) if cand_scale is None else cand_scale)  # (O, F) m^2, 0: quadratic
        self.weights = t([weights[k] for k in TERMS])
        self.alpha = alpha
        self.palm_point, self.palm_weight, self.fc_length = palm_point(hand), float(palm_weight), float(fc_length)
        self.pre_fraction, self.use_pre = float(pre_fraction), float(weights.get("pre", 0.0)) > 0.0
        self.open_pose = t(hand.open_pose)
        self.close_mask = t(hand.squeeze_joints.astype(np.float64))  # the joints the verifier opens and closes
        g = hand.geoms
        self.geom_link = torch.as_tensor([x.link for x in g], dtype=torch.long, device=self.device)
        self.geom_kind = torch.tensor([GEOM_KINDS[x.kind] for x in g], device=self.device)
        self.geom_R = t(np.stack([x.pose.R for x in g]))
        self.geom_p = t(np.stack([x.pose.p for x in g]))
        self.geom_size = t(np.array([list(x.size) + [0.0] * (3 - len(x.size)) for x in g]))
        self.sl = hand.point_slices
        self.radius = t(hand.points.radius)
        self.pairs = torch.as_tensor(hand.self_collision_pairs + self.sl["sphere"].start, dtype=torch.long, device=self.device)
        # the touch term's candidates per finger (global point indices); default: every contact candidate
        F = len(hand.fingers)
        if touch_start is None or touch_idx is None:
            base = self.sl["contact"].start
            self.touch = [base + np.nonzero(hand.contacts.finger == f)[0] for f in range(F)]
        else:
            self.touch = [np.asarray(touch_idx)[touch_start[f]:touch_start[f + 1]] for f in range(F)]
        self.use_touch = float(weights.get("touch", 0.0)) > 0.0
        self.palm = torch.as_tensor(palm_points(hand), dtype=torch.long, device=self.device)
        self.squeeze_contact, self.squeeze_floor = float(squeeze_contact), float(squeeze_floor)
        self.use_sqz = float(weights.get("sqz", 0.0)) > 0.0

    def _per_object(self, grasp_object, pts, fn):
        """Apply a mesh function to points (N, K, 3), grouping grasps by object."""
        out = torch.zeros(pts.shape[:2], dtype=self.dtype, device=self.device)
        for o, mesh in enumerate(self.meshes):
            sel = grasp_object == o
            if sel.any():
                out = out.index_put((sel.nonzero()[:, 0],), fn(mesh, pts[sel].reshape(-1, 3)).reshape(int(sel.sum()), -1))
        return out

    def terms(self, root_pos, root_quat, q, grasp_object, hand_sel, obj_sel):
        """(N, len(TERMS)) energy terms; root_quat (w, x, y, z)."""
        n = q.shape[0]
        LR, LP = self.fk.links_world(root_pos, root_quat, q)
        x, nrm = self.fk.points(LR, LP)
        ar = torch.arange(n, device=self.device)
        h = x[ar[:, None], hand_sel]  # (N, F, 3)
        nh = -nrm[ar[:, None], hand_sel]
        stab = self._per_object(grasp_object, h, TorchMesh.distance).sum(1)
        has = obj_sel >= 0
        k = obj_sel.clamp(min=0)
        fidx = torch.arange(hand_sel.shape[1], device=self.device)[None].expand_as(k)
        o = self.cand_pos[grasp_object[:, None], fidx, k]
        on = self.cand_normal[grasp_object[:, None], fidx, k]
        w = self.cand_weight[grasp_object[:, None], fidx]
        quad = ((h - o) ** 2).sum(-1) + self.alpha * (1 - (nh * on).sum(-1))
        s = self.cand_scale[grasp_object[:, None], fidx]
        quad = torch.where((s > 0) & (quad > s), s * (1 + torch.log(quad.clamp(min=1e-30) / s.clamp(min=1e-30))), quad)
        prior = torch.where(has, w * quad, torch.zeros_like(stab[:, None])).sum(1)
        aux_pts = x[:, self.sl["aux"]]
        aux = self._per_object(grasp_object, aux_pts, TorchMesh.distance).mean(1) if aux_pts.shape[1] else torch.zeros_like(stab)
        joint = (torch.relu(q - torch.as_tensor(self.hand.upper, dtype=self.dtype, device=self.device))
                 + torch.relu(torch.as_tensor(self.hand.lower, dtype=self.dtype, device=self.device) - q)).sum(1)
        pen = self._pen(LR, LP, x, grasp_object)
        if len(self.pairs):
            d = (x[:, self.pairs[:, 0]] - x[:, self.pairs[:, 1]])
            spen = torch.relu(self.radius[self.pairs[:, 0]] + self.radius[self.pairs[:, 1]] - torch.sqrt((d ** 2).sum(-1) + 1e-12)).sum(1)
        else:
            spen = torch.zeros_like(stab)
        pre = torch.zeros_like(stab)
        if self.use_pre or self.use_sqz:  # the pre-grasp: the closing joints opened pre_fraction of the way towards the open pose
            lo = torch.as_tensor(self.hand.lower, dtype=self.dtype, device=self.device)
            hi = torch.as_tensor(self.hand.upper, dtype=self.dtype, device=self.device)
            # clamp as Warp's (the gradient passes at the limits; torch.maximum would halve it at a tie)
            q_pre = torch.clamp(q + self.pre_fraction * self.close_mask * (self.open_pose - q), lo, hi)
            PR, PP = self.fk.links_world(root_pos, root_quat, q_pre)
            x_pre = self.fk.points(PR, PP)[0]
        if self.use_pre:
            pre = self._pen(PR, PP, x_pre, grasp_object)
        # force closure: unit forces along the inward normals of the fingers' points and the palm's centre
        cx = torch.cat([h, x[:, self.palm_point][:, None]], 1)  # (N, F + 1, 3)
        cn = torch.cat([nh, -self.palm_weight * nrm[:, self.palm_point][:, None]], 1)  # weighted
        cw = torch.ones(cx.shape[1], dtype=self.dtype, device=self.device)
        cw[-1] = self.palm_weight
        c = (cw[None, :, None] * cx).sum(1) / cw.sum()
        force = cn.sum(1)
        torque = torch.cross(cx - c[:, None], cn, dim=-1).sum(1)
        fc = (force ** 2).sum(-1) + (torque ** 2).sum(-1) / self.fc_length ** 2
        touch = torch.zeros_like(stab)
        if self.use_touch:  # fingers without a target: the distance of their closest candidate (chosen without gradient)
            for f, idx in enumerate(self.touch):
                free = ~has[:, f]
                if not free.any() or not len(idx):
                    continue
                c, _ = self._closest_candidate(x, grasp_object, idx)
                d = self._per_object(grasp_object, x[ar, c][:, None], TorchMesh.distance)[:, 0]
                touch = touch + torch.where(free, d, torch.zeros_like(d))
        sqz = self._squeeze(x, nrm, x_pre, grasp_object) if self.use_sqz else torch.zeros_like(stab)
        return torch.stack([prior, stab, aux, joint, pen, spen, fc, pre, touch, sqz], dim=1)

    def _closest_candidate(self, x, grasp_object, idx):
        """Per grasp, the point index among ``idx`` (a finger's candidates) closest to the surface (the first of
        equals) and its distance, both without gradient (Warp's ``closest_candidate``)."""
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.device)
        with torch.no_grad():
            dist = self._per_object(grasp_object, x[:, idx], TorchMesh.distance)
            best = dist.argmin(1)
        return idx[best], dist[torch.arange(x.shape[0], device=self.device), best]

    def _squeeze(self, x, nrm, x_pre, grasp_object):
        """(N,) the squeeze term: the touching fingers' pushes from the pre-grasp, the unopposed part of their sum
        (after the palm's reaction along its touching points' mean normal, into the object) over the sum of their magnitudes."""
        n = x.shape[0]
        ar = torch.arange(n, device=self.device)
        force = torch.zeros(n, 3, dtype=self.dtype, device=self.device)
        push = torch.zeros(n, dtype=self.dtype, device=self.device)
        for idx in self.touch:
            if not len(idx):
                continue
            c, dist = self._closest_candidate(x, grasp_object, idx)
            on = dist < self.squeeze_contact
            nin = nrm[ar, c]  # the finger surface's outward normal: into the object
            f = torch.relu(((x[ar, c] - x_pre[ar, c]) * nin).sum(-1)) * on
            force = force + f[:, None] * nin
            push = push + f
        palm = torch.zeros(n, 3, dtype=self.dtype, device=self.device)
        if len(self.palm):
            with torch.no_grad():
                on = self._per_object(grasp_object, x[:, self.palm], TorchMesh.distance) < self.squeeze_contact
            palm = (nrm[:, self.palm] * on[..., None]).sum(1)
        pl2 = (palm ** 2).sum(-1)
        has_palm = pl2 > 1e-18
        npalm = palm / torch.sqrt(torch.where(has_palm, pl2, torch.ones_like(pl2)))[:, None]
        lam = torch.relu(-(force * npalm).sum(-1)) * has_palm
        r = force + lam[:, None] * npalm
        val = torch.sqrt((r ** 2).sum(-1) + 1e-12) / (push + self.squeeze_floor)
        return torch.where(push > 0, val, torch.zeros_like(val))

    def _pen(self, LR, LP, x, grasp_object):
        """(N,) the penetration term of hands with link poses (LR, LP) and points x: object samples inside
        the hand primitives plus the keypoint spheres inside the object."""
        GR, GP = LR[:, self.geom_link], LP[:, self.geom_link]  # (N, G, 3, 3), (N, G, 3)
        R = GR @ self.geom_R
        p = (GR @ self.geom_p[..., None])[..., 0] + GP
        s = self.samples[grasp_object]  # (N, S, 3)
        local = torch.einsum("ngji,nsgj->nsgi", R, s[:, :, None, :] - p[:, None])  # R^T (s - p)
        size = self.geom_size
        z = torch.maximum(torch.minimum(local[..., 2], size[:, 1]), -size[:, 1])
        cap = size[:, 0] - torch.sqrt(local[..., 0] ** 2 + local[..., 1] ** 2 + (local[..., 2] - z) ** 2 + 1e-12)
        sph = size[:, 0] - torch.sqrt((local ** 2).sum(-1) + 1e-12)
        cyl = torch.minimum(size[:, 0] - torch.sqrt(local[..., 0] ** 2 + local[..., 1] ** 2 + 1e-12), size[:, 1] - local[..., 2].abs())
        box = torch.minimum(torch.minimum(size[:, 0] - local[..., 0].abs(), size[:, 1] - local[..., 1].abs()), size[:, 2] - local[..., 2].abs())
        kind = self.geom_kind
        depth = torch.where(kind == GEOM_CAPSULE, cap, torch.where(kind == GEOM_SPHERE, sph, torch.where(kind == GEOM_CYLINDER, cyl, box)))
        pen = torch.relu(depth).sum((1, 2))
        sph_pts = x[:, self.sl["sphere"]]
        if sph_pts.shape[1]:
            sd = self._per_object(grasp_object, sph_pts, TorchMesh.signed_distance)
            pen = pen + torch.relu(self.radius[self.sl["sphere"]] - sd).sum(1)
        return pen

    def total(self, terms):
        return terms @ self.weights

