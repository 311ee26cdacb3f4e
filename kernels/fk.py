"""Batched forward kinematics of a hand over N grasps g = (T, theta).

Three small kernels, each launched over (grasp, item):

* ``_link_poses``: world pose of every link. A thread walks the link's ancestor chain (a padded,
  fixed-length table, so the loop unrolls and ``wp.Tape`` differentiates it) and composes
  ``origin * Rot(axis, q_j) * post`` for each, mimic joints resolved inline as
  ``q_j = mult_j * q[src_j] + offset_j``.
* ``_point_poses``: world positions and normals of the annotated points.
* ``_full_joint_q``: the values of all joints (mimic joints included), e.g. for Newton.

Quaternions are Warp's (x, y, z, w) here; :func:`fk` converts from cordex's (w, x, y, z).
The plain reference is :meth:`cordex_warp.hands.model.HandModel.fk_numpy`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

MAX_DEPTH = 16  # longest chain from a link to the root (root excluded) that the kernel supports

_JOINT_FIXED = wp.constant(0)
_JOINT_REVOLUTE = wp.constant(1)
_JOINT_PRISMATIC = wp.constant(2)


@wp.func
def joint_transform(jtype: int, origin: wp.transform, axis: wp.vec3, post: wp.transform, qv: float):
    """Parent-link-from-child-link transform of one joint at value ``qv``."""
    j = wp.transform_identity()
    if jtype == _JOINT_REVOLUTE:
        j = wp.transform(wp.vec3(0.0), wp.quat_from_axis_angle(axis, qv))
    if jtype == _JOINT_PRISMATIC:
        j = wp.transform(axis * qv, wp.quat_identity())
    return wp.transform_multiply(wp.transform_multiply(origin, j), post)


@wp.kernel
def _link_poses(
    # Model:
    link_ancestors: wp.array2d(dtype=wp.int32),
    link_type: wp.array(dtype=wp.int32),
    link_joint: wp.array(dtype=wp.int32),
    link_origin: wp.array(dtype=wp.transform),
    link_axis: wp.array(dtype=wp.vec3),
    link_post: wp.array(dtype=wp.transform),
    joint_src: wp.array(dtype=wp.int32),
    joint_mult: wp.array(dtype=float),
    joint_offset: wp.array(dtype=float),
    # Data in:
    root_pos: wp.array(dtype=wp.vec3),
    root_quat: wp.array(dtype=wp.quat),
    q: wp.array2d(dtype=float),
    # Data out:
    link_pose: wp.array2d(dtype=wp.transform),
):
    n, l = wp.tid()
    x = wp.transform_identity()
    for k in range(wp.static(MAX_DEPTH)):
        a = link_ancestors[l, k]
        if a > 0:
            j = link_joint[a]
            qv = float(0.0)
            if j >= 0:
                qv = joint_mult[j] * q[n, joint_src[j]] + joint_offset[j]
            x = wp.transform_multiply(joint_transform(link_type[a], link_origin[a], link_axis[a], link_post[a], qv), x)
    root = wp.transform(root_pos[n], wp.normalize(root_quat[n]))
    link_pose[n, l] = wp.transform_multiply(root, x)


@wp.kernel
def _point_poses(
    # Model:
    point_link: wp.array(dtype=wp.int32),
    point_local: wp.array(dtype=wp.vec3),
    point_normal_local: wp.array(dtype=wp.vec3),
    # Data in:
    link_pose: wp.array2d(dtype=wp.transform),
    # Data out:
    point_pos: wp.array2d(dtype=wp.vec3),
    point_normal: wp.array2d(dtype=wp.vec3),
):
    n, p = wp.tid()
    x = link_pose[n, point_link[p]]
    point_pos[n, p] = wp.transform_point(x, point_local[p])
    point_normal[n, p] = wp.transform_vector(x, point_normal_local[p])


@wp.kernel
def _full_joint_q(
    # Model:
    joint_src: wp.array(dtype=wp.int32),
    joint_mult: wp.array(dtype=float),
    joint_offset: wp.array(dtype=float),
    # Data in:
    q: wp.array2d(dtype=float),
    # Data out:
    q_full: wp.array2d(dtype=float),
):
    n, j = wp.tid()
    q_full[n, j] = joint_mult[j] * q[n, joint_src[j]] + joint_offset[j]


@dataclass
class HandArrays:
    """A :class:`~cordex_warp.hands.model.HandModel` on a Warp device (static, built once)."""

    device: object
    dof: int
    num_links: int
    num_joints: int
    num_points: int
    point_slices: dict
    link_ancestors: wp.array
    link_type: wp.array
    link_joint: wp.array
    link_origin: wp.array
    link_axis: wp.array
    link_post: wp.array
    joint_src: wp.array
    joint_mult: wp.array
    joint_offset: wp.array
    point_link: wp.array
    point_local: wp.array
    point_normal_local: wp.array
    point_radius: wp.array

    @staticmethod
    def from_model(hand, device=None) -> "HandArrays":
        device = wp.get_device(device)
        L = hand.num_links
        anc = -np.ones((L, MAX_DEPTH), np.int32)
        for l in range(L):
            chain, a = [], l
            while a > 0:
                chain.append(a)
                a = hand.link_parent[a]
            if len(chain) > MAX_DEPTH:
                from ..errors import CordexError

                raise CordexError(f"hand '{hand.name}'", f"kinematic chain deeper than {MAX_DEPTH} links")
            anc[l, : len(chain)] = chain
        types = np.zeros(L, np.int32)
        for i, l in enumerate(hand.links):
            if l.joint is not None:
                types[i] = 1 if hand.joints[hand.link_joint[i]].type == "revolute" else 2

        def tf(poses):
            return np.array([np.concatenate([p.p, p.q[1:], p.q[:1]]) for p in poses], np.float32)

        f32 = np.float32
        pts = hand.points
        return HandArrays(
            device=device,
            dof=hand.dof,
            num_links=L,
            num_joints=len(hand.joints),
            num_points=len(pts),
            point_slices=dict(hand.point_slices),
            link_ancestors=wp.array(anc, dtype=wp.int32, device=device),
            link_type=wp.array(types, dtype=wp.int32, device=device),
            link_joint=wp.array(hand.link_joint, dtype=wp.int32, device=device),
            link_origin=wp.array(tf([l.origin for l in hand.links]), dtype=wp.transform, device=device),
            link_axis=wp.array(np.array([l.axis for l in hand.links], f32), dtype=wp.vec3, device=device),
            link_post=wp.array(tf([l.post for l in hand.links]), dtype=wp.transform, device=device),
            joint_src=wp.array(hand.joint_src, dtype=wp.int32, device=device),
            joint_mult=wp.array(hand.joint_mult.astype(f32), dtype=float, device=device),
            joint_offset=wp.array(hand.joint_offset.astype(f32), dtype=float, device=device),
            point_link=wp.array(pts.link, dtype=wp.int32, device=device),
            point_local=wp.array(pts.pos.astype(f32), dtype=wp.vec3, device=device),
            point_normal_local=wp.array(pts.normal.astype(f32), dtype=wp.vec3, device=device),
            point_radius=wp.array(pts.radius.astype(f32), dtype=float, device=device),
        )


@dataclass
class FKData:
    """Per-batch state: inputs (root pose, actuated q) and FK outputs, all (N, ...)."""

    root_pos: wp.array  # (N,) vec3
    root_quat: wp.array  # (N,) quat, Warp order (x, y, z, w)
    q: wp.array  # (N, dof)
    link_pose: wp.array  # (N, L) transform
    point_pos: wp.array  # (N, P) vec3
    point_normal: wp.array  # (N, P) vec3
    q_full: wp.array  # (N, J)

    @property
    def num_grasps(self) -> int:
        return self.q.shape[0]

    @staticmethod
    def zeros(m: HandArrays, n: int, requires_grad: bool = False) -> "FKData":
        kw = dict(device=m.device, requires_grad=requires_grad)
        quat = np.tile(np.array([0, 0, 0, 1], np.float32), (n, 1))
        return FKData(
            root_pos=wp.zeros(n, dtype=wp.vec3, **kw),
            root_quat=wp.array(quat, dtype=wp.quat, **kw),
            q=wp.zeros((n, m.dof), dtype=float, **kw),
            link_pose=wp.zeros((n, m.num_links), dtype=wp.transform, **kw),
            point_pos=wp.zeros((n, m.num_points), dtype=wp.vec3, **kw),
            point_normal=wp.zeros((n, m.num_points), dtype=wp.vec3, **kw),
            q_full=wp.zeros((n, m.num_joints), dtype=float, **kw),
        )


def forward_kinematics(m: HandArrays, d: FKData):
    """Link poses and annotated points of every grasp in ``d`` (differentiable with wp.Tape)."""
    n = d.num_grasps
    wp.launch(
        _link_poses,
        dim=(n, m.num_links),
        inputs=[m.link_ancestors, m.link_type, m.link_joint, m.link_origin, m.link_axis, m.link_post,
                m.joint_src, m.joint_mult, m.joint_offset, d.root_pos, d.root_quat, d.q],
        outputs=[d.link_pose],
        device=m.device,
    )
    if m.num_points:
        wp.launch(
            _point_poses,
            dim=(n, m.num_points),
            inputs=[m.point_link, m.point_local, m.point_normal_local, d.link_pose],
            outputs=[d.point_pos, d.point_normal],
            device=m.device,
        )


def full_joint_q(m: HandArrays, d: FKData):
    """Fill ``d.q_full`` with every joint's value (mimic couplings applied)."""
    wp.launch(_full_joint_q, dim=(d.num_grasps, m.num_joints),
              inputs=[m.joint_src, m.joint_mult, m.joint_offset, d.q], outputs=[d.q_full], device=m.device)


def fk(hand, root_pos, root_quat, q, device=None):
    """Convenience: FK for NumPy inputs (root_quat in (w, x, y, z)); returns NumPy outputs.

    Returns a dict with ``link_pos`` (N, L, 3), ``link_quat`` (N, L, 4, wxyz), ``points`` (N, P, 3),
    ``normals`` (N, P, 3) and ``q_full`` (N, J).
    """
    m = hand if isinstance(hand, HandArrays) else HandArrays.from_model(hand, device)
    q = np.asarray(q, np.float32).reshape(-1, m.dof)
    n = q.shape[0]
    d = FKData.zeros(m, n)
    root_quat = np.asarray(root_quat, np.float64).reshape(n, 4)
    d.root_pos.assign(np.asarray(root_pos, np.float32).reshape(n, 3))
    d.root_quat.assign(np.concatenate([root_quat[:, 1:], root_quat[:, :1]], axis=1).astype(np.float32))
    d.q.assign(q)
    forward_kinematics(m, d)
    full_joint_q(m, d)
    lp = d.link_pose.numpy()
    return {
        "link_pos": lp[..., :3],
        "link_quat": np.concatenate([lp[..., 6:7], lp[..., 3:6]], axis=-1),
        "points": d.point_pos.numpy(),
        "normals": d.point_normal.numpy(),
        "q_full": d.q_full.numpy(),
    }
