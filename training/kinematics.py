"""Differentiable hand kinematics in torch, through pytorch-kinematics on the hand's URDF.

The training loop and the grasp recovery (IK) need FK in torch; this builds a
pytorch-kinematics chain from :func:`cordex_warp.hands.formats.to_urdf`, applies the hand's mimic
couplings (pytorch-kinematics has none), and places the chain at batched root poses.
"""

from __future__ import annotations

import numpy as np
import torch


def quat_wxyz_to_matrix(q: torch.Tensor) -> torch.Tensor:
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(q.shape[:-1] + (3, 3))


class TorchHandFK:
    """Batched, differentiable FK of a :class:`~cordex_warp.hands.model.HandModel` in torch."""

    def __init__(self, hand, device="cpu", dtype=torch.float32):
        import pytorch_kinematics as pk

        from ..hands.formats import to_urdf

        self.hand = hand
        self.device, self.dtype = torch.device(device), dtype
        self.chain = pk.build_chain_from_urdf(to_urdf(hand).encode()).to(device=self.device, dtype=dtype)
        names = self.chain.get_joint_parameter_names()
        jidx = {j.name: i for i, j in enumerate(hand.joints)}
        order = [jidx[n] for n in names]
        self.src = torch.as_tensor(hand.joint_src[order], dtype=torch.long, device=self.device)
        self.mult = torch.as_tensor(hand.joint_mult[order], dtype=dtype, device=self.device)
        self.offset = torch.as_tensor(hand.joint_offset[order], dtype=dtype, device=self.device)
        pts = hand.points
        self.point_link_names = [hand.links[i].name for i in pts.link]
        self.point_pos = torch.as_tensor(pts.pos, dtype=dtype, device=self.device)
        self.point_normal = torch.as_tensor(pts.normal, dtype=dtype, device=self.device)

    def link_matrices(self, root_pos: torch.Tensor, root_quat: torch.Tensor, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """World 4x4 matrices (N, 4, 4) of every link; ``root_quat`` is (w, x, y, z)."""
        th = q[:, self.src] * self.mult + self.offset
        local = self.chain.forward_kinematics(th)
        root = torch.eye(4, dtype=self.dtype, device=self.device).repeat(q.shape[0], 1, 1)
        root[:, :3, :3] = quat_wxyz_to_matrix(root_quat)
        root[:, :3, 3] = root_pos
        return {name: root @ t.get_matrix() for name, t in local.items()}

    def link_stack(self, root_pos: torch.Tensor, root_quat: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """World 4x4 matrices (N, L, 4, 4) of every link, in the hand model's link order."""
        mats = self.link_matrices(root_pos, root_quat, q)
        return torch.stack([mats[l.name] for l in self.hand.links], dim=1)

    def points(self, root_pos, root_quat, q):
        """World positions and normals (N, P, 3) of all annotated points (the hand's point table)."""
        mats = self.link_matrices(root_pos, root_quat, q)
        M = torch.stack([mats[n] for n in self.point_link_names], dim=1)  # (N, P, 4, 4)
        x = torch.einsum("npij,pj->npi", M[..., :3, :3], self.point_pos) + M[..., :3, 3]
        nrm = torch.einsum("npij,pj->npi", M[..., :3, :3], self.point_normal)
        return x, nrm


def quat_wxyz_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of (w, x, y, z) quaternions (..., 4)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def rotvec_to_quat_wxyz(v: torch.Tensor) -> torch.Tensor:
    """(w, x, y, z) quaternions (..., 4) of rotation vectors (..., 3) (axis times angle, radians)."""
    angle = v.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    # sin(a/2)/a, with its series near 0
    k = torch.where(angle > 1e-8, torch.sin(half) / angle.clamp_min(1e-30), 0.5 - angle * angle / 48.0)
    return torch.cat([torch.cos(half), v * k], -1)


def as_tensor(x, like: TorchHandFK) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=like.dtype, device=like.device)
