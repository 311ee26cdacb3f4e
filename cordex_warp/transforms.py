"""Rigid transforms in NumPy, batched over leading axes.

Convention (used everywhere in cordex-warp's API and files): a pose is a position (x, y, z) in
metres and a unit quaternion **(w, x, y, z)**, real part first, as in USD, MuJoCo and
pytorch-kinematics. Warp and Newton store quaternions as (x, y, z, w); the conversion happens
only at that boundary (:func:`wxyz_to_xyzw`, :func:`xyzw_to_wxyz`).
"""

from __future__ import annotations

import numpy as np


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q)
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors ``v`` (..., 3) rotated by (w, x, y, z) quaternions ``q`` (..., 4)."""
    return np.einsum("...ij,...j->...i", quat_to_mat(q), np.asarray(v, dtype=np.float64))


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of (w, x, y, z) quaternions (normalised first)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(m.shape[:-1] + (3, 3))


def mat_to_quat(m: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternions with w >= 0 of rotation matrices (..., 3, 3) (Shepperd's method,
    batched: each matrix uses the best-conditioned of the four forms)."""
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    r = m.reshape(-1, 3, 3)
    t = np.trace(r, axis1=1, axis2=2)
    d0, d1, d2 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    a, b = r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0]
    c, e = r[:, 1, 0] - r[:, 0, 1], r[:, 0, 1] + r[:, 1, 0]
    f, g = r[:, 0, 2] + r[:, 2, 0], r[:, 1, 2] + r[:, 2, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        s0 = np.sqrt(np.maximum(t + 1.0, 0)) * 2
        s1 = np.sqrt(np.maximum(1.0 + d0 - d1 - d2, 0)) * 2
        s2 = np.sqrt(np.maximum(1.0 + d1 - d0 - d2, 0)) * 2
        s3 = np.sqrt(np.maximum(1.0 + d2 - d0 - d1, 0)) * 2
        forms = np.stack([np.stack([0.25 * s0, a / s0, b / s0, c / s0], -1),
                          np.stack([a / s1, 0.25 * s1, e / s1, f / s1], -1),
                          np.stack([b / s2, e / s2, 0.25 * s2, g / s2], -1),
                          np.stack([c / s3, f / s3, g / s3, 0.25 * s3], -1)], 1)
    pick = np.where(t > 0, 0, np.where((d0 > d1) & (d0 > d2), 1, np.where(d1 > d2, 2, 3)))
    out = forms[np.arange(len(r)), pick]
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    return quat_normalize(out).reshape(shape + (4,))


def pose_mul(pa, qa, pb, qb) -> tuple[np.ndarray, np.ndarray]:
    """The composition a * b of poses (positions (..., 3), (w, x, y, z) quaternions (..., 4)):
    b's frame expressed in the frame a is expressed in."""
    return np.asarray(pa, np.float64) + quat_rotate(qa, pb), quat_normalize(quat_mul(qa, qb))


def pose_inv(p, q) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of poses (positions (..., 3), (w, x, y, z) quaternions (..., 4))."""
    qi = quat_conj(quat_normalize(q))
    return -quat_rotate(qi, p), qi


def axis_angle_quat(axis, angle) -> np.ndarray:
    """(w, x, y, z) quaternion of a rotation by ``angle`` (radians) about ``axis``."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * axis], axis=-1)


def rpy_to_mat(rpy) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes x, y, z) to a rotation matrix."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def mat_to_rpy(m: np.ndarray) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    sp = -m[2, 0]
    if abs(sp) < 1 - 1e-9:
        p = np.arcsin(sp)
        r = np.arctan2(m[2, 1], m[2, 2])
        y = np.arctan2(m[1, 0], m[0, 0])
    else:  # gimbal lock: put all of the yaw-roll into yaw
        p = np.pi / 2 * np.sign(sp)
        r = 0.0
        y = np.arctan2(-m[0, 1], m[1, 1])
    return np.array([r, p, y])


def rotation_between(a, b) -> np.ndarray:
    """Smallest rotations (w, x, y, z) taking unit vectors ``a`` (..., 3) to ``b`` (..., 3)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    a, b = np.broadcast_arrays(a, b)
    c = np.cross(a, b)
    d = np.sum(a * b, axis=-1)
    q = np.concatenate([(1.0 + d)[..., None], c], axis=-1)
    opposite = d < -1 + 1e-12
    if np.any(opposite):  # rotate pi about any axis orthogonal to a
        ortho = np.cross(a, [1.0, 0.0, 0.0])
        weak = np.linalg.norm(ortho, axis=-1) < 1e-6
        ortho = np.where(weak[..., None], np.cross(a, [0.0, 1.0, 0.0]), ortho)
        with np.errstate(invalid="ignore", divide="ignore"):
            q = np.where(opposite[..., None], axis_angle_quat(ortho, np.pi), q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


class Pose:
    """A rigid transform: ``x_parent = R @ x_child + p``; quaternion (w, x, y, z)."""

    __slots__ = ("p", "q")

    def __init__(self, p=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0)):
        self.p = np.asarray(p, dtype=np.float64).reshape(3)
        self.q = quat_normalize(np.asarray(q, dtype=np.float64).reshape(4))

    @staticmethod
    def from_matrix(m: np.ndarray) -> "Pose":
        m = np.asarray(m, dtype=np.float64)
        return Pose(m[:3, 3], mat_to_quat(m[:3, :3]))

    @property
    def R(self) -> np.ndarray:
        return quat_to_mat(self.q)

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.p
        return m

    def __mul__(self, other: "Pose") -> "Pose":
        return Pose(self.p + self.R @ other.p, quat_mul(self.q, other.q))

    def inverse(self) -> "Pose":
        qi = quat_conj(self.q)
        return Pose(-(quat_to_mat(qi) @ self.p), qi)

    def apply(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) @ self.R.T + self.p

    def is_identity(self, tol: float = 1e-9) -> bool:
        return bool(np.abs(self.p).max() < tol and abs(abs(self.q[0]) - 1.0) < tol)

    def as_array(self) -> np.ndarray:
        """7 numbers: position then (w, x, y, z)."""
        return np.concatenate([self.p, self.q])

    def __repr__(self) -> str:
        return f"Pose(p={self.p.round(6).tolist()}, q={self.q.round(6).tolist()})"
