"""The static description of a dexterous hand: kinematic tree, collision primitives, annotations.

A :class:`HandModel` is plain NumPy on the host. It is built once (from the built-in definitions,
an MJCF/URDF file plus an annotation file, or a cordex hand USD file), validated, and then copied
to a Warp device with :meth:`HandModel.to_device` for the batched kernels.

Kinematic convention (URDF's, extended for MJCF): every non-root link ``l`` hangs from its parent
through

    X_parent_link(q) = origin[l] * Rot(axis[l], q_j) * post[l]

where ``origin`` maps the joint frame into the parent link frame, ``axis`` is the joint axis in the
joint frame and ``post`` maps the link frame into the joint frame (identity for URDF; MJCF bodies
whose joint sits off the body origin need it). Fixed links have no joint. Prismatic joints
translate along ``axis`` instead.

The actuated degrees of freedom ``q`` (length :attr:`HandModel.dof`) drive all joints through
``q_full[j] = joint_mult[j] * q[joint_src[j]] + joint_offset[j]``: actuated joints have multiplier
1 and offset 0, mimic joints follow their leader (chains of mimics are resolved to the actuated
joint at the root of the chain).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import CordexError
from ..transforms import Pose, quat_to_mat

FINGERS = ("thumb", "index", "middle", "ring", "little")
SEGMENTS = ("middle", "distal")  # contact candidates lie on the middle and distal links


@dataclass
class Joint:
    name: str
    type: str  # "revolute" or "prismatic"
    lower: float
    upper: float
    mimic: str | None = None  # leader joint name
    multiplier: float = 1.0
    offset: float = 0.0
    effort: float = 10.0
    velocity: float = 3.0


@dataclass
class Link:
    name: str
    parent: int  # index of the parent link, -1 for the root
    joint: str | None  # joint that moves this link; None means fixed to its parent
    origin: Pose = field(default_factory=Pose)
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    post: Pose = field(default_factory=Pose)
    mass: float = 0.01


@dataclass
class Geom:
    """A collision primitive on a link.

    kind "capsule": size = (radius, half_height), axis along local z, centred at ``pose``;
    kind "box": size = half extents (x, y, z); kind "sphere": size = (radius,).
    """

    link: int
    kind: str
    pose: Pose
    size: tuple


@dataclass
class PointSet:
    """Points fixed on links: positions and unit normals in the link frame."""

    link: np.ndarray  # (P,) int
    pos: np.ndarray  # (P, 3)
    normal: np.ndarray  # (P, 3), zero where a point has no normal
    finger: np.ndarray  # (P,) index into HandModel.fingers, -1 for none
    segment: np.ndarray  # (P,) index into SEGMENTS, -1 for none
    radius: np.ndarray  # (P,) sphere radius (self-penetration keypoints), 0 otherwise

    @staticmethod
    def empty() -> "PointSet":
        return PointSet(
            np.zeros(0, np.int32), np.zeros((0, 3)), np.zeros((0, 3)),
            np.zeros(0, np.int32), np.zeros(0, np.int32), np.zeros(0),
        )

    @staticmethod
    def concat(sets: list["PointSet"]) -> "PointSet":
        if not sets:
            return PointSet.empty()
        return PointSet(
            np.concatenate([s.link for s in sets]).astype(np.int32),
            np.concatenate([s.pos for s in sets]).reshape(-1, 3),
            np.concatenate([s.normal for s in sets]).reshape(-1, 3),
            np.concatenate([s.finger for s in sets]).astype(np.int32),
            np.concatenate([s.segment for s in sets]).astype(np.int32),
            np.concatenate([s.radius for s in sets]).astype(np.float64),
        )

    def __len__(self) -> int:
        return int(self.link.shape[0])


POINT_KINDS = ("fingertip", "contact", "aux", "sphere")


@dataclass
class HandModel:
    """Static hand description (host side). See the module docstring for conventions."""

    name: str
    links: list[Link]
    joints: list[Joint]
    actuated: list[str]  # joint names, in the order of the DoF vector q
    geoms: list[Geom]
    fingers: tuple[str, ...]
    fingertips: PointSet  # one point per finger, in the order of ``fingers``
    contacts: PointSet  # contact candidates on middle/distal links
    aux: PointSet  # auxiliary contact points (palm, proximal links)
    spheres: PointSet  # self-penetration keypoints with radii
    open_pose: np.ndarray  # (dof,)
    close_direction: np.ndarray  # (dof,)
    description: str = ""
    source: str = "builtin"

    def __post_init__(self):
        self._derive()

    # ------------------------------------------------------------------ derived tables
    def _derive(self):
        name = f"hand '{self.name}'"
        lnames = [l.name for l in self.links]
        if len(set(lnames)) != len(lnames):
            raise CordexError(name, "duplicate link names")
        jnames = [j.name for j in self.joints]
        if len(set(jnames)) != len(jnames):
            raise CordexError(name, "duplicate joint names")
        if not self.links or self.links[0].parent != -1:
            raise CordexError(name, "the first link must be the root (parent -1)")
        for i, l in enumerate(self.links[1:], start=1):
            if not (0 <= l.parent < i):
                raise CordexError(f"{name} link '{l.name}'", "links must be ordered parents first")
            if l.joint is not None and l.joint not in jnames:
                raise CordexError(f"{name} link '{l.name}'", f"unknown joint '{l.joint}'")
            if np.linalg.norm(l.axis) < 1e-9:
                raise CordexError(f"{name} link '{l.name}'", "zero joint axis")
            l.axis = np.asarray(l.axis, dtype=np.float64) / np.linalg.norm(l.axis)
        jidx = {n: i for i, n in enumerate(jnames)}
        moving = [l.joint for l in self.links if l.joint is not None]
        if sorted(moving) != sorted(jnames):
            raise CordexError(name, "every joint must move exactly one link")
        for j in self.joints:
            if j.type not in ("revolute", "prismatic"):
                raise CordexError(f"{name} joint '{j.name}'", f"unsupported joint type '{j.type}'")
            if not (np.isfinite(j.lower) and np.isfinite(j.upper)) or j.lower > j.upper:
                raise CordexError(f"{name} joint '{j.name}'", f"bad limits [{j.lower}, {j.upper}]")
        act = {n: i for i, n in enumerate(self.actuated)}
        for n in self.actuated:
            if n not in jidx:
                raise CordexError(name, f"actuated joint '{n}' does not exist")
            if self.joints[jidx[n]].mimic is not None:
                raise CordexError(name, f"actuated joint '{n}' is also a mimic joint")
        src = np.zeros(len(self.joints), np.int32)
        mult = np.ones(len(self.joints))
        off = np.zeros(len(self.joints))
        for i, j in enumerate(self.joints):
            m, o, cur, seen = 1.0, 0.0, j, set()
            while cur.mimic is not None:
                if cur.name in seen or cur.mimic not in jidx:
                    raise CordexError(f"{name} joint '{j.name}'", f"bad mimic leader '{cur.mimic}'")
                seen.add(cur.name)
                # cur = mult*leader + off  =>  compose
                o = o + m * cur.offset
                m = m * cur.multiplier
                cur = self.joints[jidx[cur.mimic]]
            if cur.name not in act:
                raise CordexError(f"{name} joint '{j.name}'", f"joint '{cur.name}' is neither actuated nor a mimic")
            src[i], mult[i], off[i] = act[cur.name], m, o
        self.joint_src, self.joint_mult, self.joint_offset = src, mult, off
        self.link_joint = np.array(
            [jidx[l.joint] if l.joint is not None else -1 for l in self.links], np.int32
        )
        self.link_parent = np.array([l.parent for l in self.links], np.int32)
        for label, ps in (("fingertips", self.fingertips), ("contacts", self.contacts),
                          ("aux", self.aux), ("spheres", self.spheres)):
            if len(ps) and (ps.link.min() < 0 or ps.link.max() >= len(self.links)):
                raise CordexError(f"{name} {label}", "point on a link that does not exist")
            for arr in (ps.pos, ps.normal, ps.radius):
                if not np.all(np.isfinite(arr)):
                    raise CordexError(f"{name} {label}", "non-finite annotation values")
        if len(self.fingertips) != len(self.fingers):
            raise CordexError(name, "need exactly one fingertip per finger")
        for arr, label in ((self.open_pose, "open pose"), (self.close_direction, "closing direction")):
            if np.asarray(arr).shape != (self.dof,):
                raise CordexError(name, f"{label} must have {self.dof} values")
        self.open_pose = np.asarray(self.open_pose, dtype=np.float64)
        self.close_direction = np.asarray(self.close_direction, dtype=np.float64)
        # all annotated points in one table, for the FK kernel
        sets = [self.fingertips, self.contacts, self.aux, self.spheres]
        self.points = PointSet.concat(sets)
        starts = np.cumsum([0] + [len(s) for s in sets])
        self.point_slices = {k: slice(int(starts[i]), int(starts[i + 1])) for i, k in enumerate(POINT_KINDS)}
        self.self_collision_pairs = self._self_collision_pairs()
        self.squeeze_joints = self._squeeze_joints()

    def _squeeze_joints(self) -> np.ndarray:
        """(dof,) bool: the closing joints that press the pads they move. From the open pose, a small closing step
        of each closing joint moves the contact candidates of some links; it presses if on every such link the
        median cosine between the candidates' motion and their outward normals exceeds 0.25 (their pads go into
        what they touch: the built-in hands' flexions measure 0.59-0.90). A closing joint that swings a finger
        sideways to its pads (the Shadow's THJ3, 0.00, which brings the thumb across the palm) shapes the hand
        but does not squeeze: the verifier's closing holds it. A closing joint that moves no candidate counts as
        pressing."""
        out = self.close_direction != 0
        if not len(self.contacts) or not out.any():
            return out
        rp, rq = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0, 0.0]])
        q = np.clip(self.open_pose, self.lower, self.upper)[None]
        x0, n0 = (x[0] for x in self.points_numpy(rp, rq, q, "contact"))
        for a in np.nonzero(out)[0]:
            dq = np.zeros_like(q)
            dq[0, a] = 1e-4 * np.sign(self.close_direction[a])
            v = self.points_numpy(rp, rq, q + dq, "contact")[0][0] - x0
            moved = np.linalg.norm(v, axis=1) > 1e-9
            for link in np.unique(self.contacts.link[moved]):
                k = moved & (self.contacts.link == link)
                cos = (v[k] * n0[k]).sum(1) / np.linalg.norm(v[k], axis=1)
                if np.median(cos) <= 0.25:
                    out[a] = False
        return out

    def _self_collision_pairs(self) -> np.ndarray:
        """Pairs of keypoint spheres (indices into ``spheres``) that may collide.

        Spheres on the same link, on links adjacent in the tree (skipping links without
        geometry, such as knuckles), or already overlapping at q = 0 are excluded.
        """
        sp = self.spheres
        if len(sp) < 2:
            return np.zeros((0, 2), np.int32)
        has_geom = np.zeros(len(self.links), bool)
        for g in self.geoms:
            has_geom[g.link] = True
        has_geom[sp.link] = True

        def geom_parent(l):
            p = self.link_parent[l]
            while p >= 0 and not has_geom[p]:
                p = self.link_parent[p]
            return p

        gp = [geom_parent(l) for l in range(len(self.links))]
        R, P = self.fk_numpy(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, self.dof)))
        c = np.einsum("lij,lj->li", R[0][sp.link], sp.pos) + P[0][sp.link]
        pairs = []
        for a in range(len(sp)):
            for b in range(a + 1, len(sp)):
                la, lb = sp.link[a], sp.link[b]
                if la == lb or gp[la] == lb or gp[lb] == la:
                    continue
                if np.linalg.norm(c[a] - c[b]) < sp.radius[a] + sp.radius[b]:
                    continue
                pairs.append((a, b))
        return np.array(pairs, np.int32).reshape(-1, 2)

    # ------------------------------------------------------------------ properties
    @property
    def dof(self) -> int:
        return len(self.actuated)

    @property
    def num_links(self) -> int:
        return len(self.links)

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def link_names(self) -> list[str]:
        return [l.name for l in self.links]

    @property
    def lower(self) -> np.ndarray:
        """Limits of the actuated DoF."""
        jidx = {j.name: j for j in self.joints}
        return np.array([jidx[n].lower for n in self.actuated])

    @property
    def upper(self) -> np.ndarray:
        jidx = {j.name: j for j in self.joints}
        return np.array([jidx[n].upper for n in self.actuated])

    @property
    def full_lower(self) -> np.ndarray:
        return np.array([j.lower for j in self.joints])

    @property
    def full_upper(self) -> np.ndarray:
        return np.array([j.upper for j in self.joints])

    def link_inertia(self, i: int) -> np.ndarray:
        """Diagonal inertia of link ``i`` about its origin: a solid ball of the link's mass whose
        radius reaches its farthest collision primitive (1 cm without any). Rough, but positive
        and of the right scale, which is what the exported formats and the PD-driven hand need."""
        r = 0.01
        for g in self.geoms:
            if g.link == i:
                r = max(r, float(np.linalg.norm(g.pose.p)) + float(max(g.size)))
        return np.full(3, 0.4 * self.links[i].mass * r * r)

    def link_index(self, name: str) -> int:
        for i, l in enumerate(self.links):
            if l.name == name:
                return i
        raise CordexError(f"hand '{self.name}'", f"no link named '{name}'")

    # ------------------------------------------------------------------ joint maps
    def check_q(self, q, what: str = "joint angles") -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise CordexError(what, f"hand '{self.name}' has {self.dof} actuated joints, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            bad = np.where(~np.all(np.isfinite(q), axis=1))[0]
            raise CordexError(what, f"non-finite values in grasp(s) {bad[:5].tolist()}")
        return q

    def full_q(self, q) -> np.ndarray:
        """Values of all joints (mimic joints included), (N, num_joints)."""
        q = self.check_q(q)
        return q[:, self.joint_src] * self.joint_mult + self.joint_offset

    def clamp(self, q) -> np.ndarray:
        return np.clip(self.check_q(q), self.lower, self.upper)

    def random_q(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.lower, self.upper, size=(n, self.dof))

    # ------------------------------------------------------------------ reference FK (NumPy)
    def fk_numpy(self, root_pos, root_quat, q):
        """Reference forward kinematics in float64.

        Args: root_pos (N, 3), root_quat (N, 4) in (w, x, y, z), q (N, dof).
        Returns: link rotations (N, L, 3, 3) and link positions (N, L, 3) in the world frame.
        """
        root_pos = np.asarray(root_pos, dtype=np.float64).reshape(-1, 3)
        Rr = quat_to_mat(np.asarray(root_quat, dtype=np.float64).reshape(-1, 4))
        qf = self.full_q(q)
        n = qf.shape[0]
        R = np.zeros((n, self.num_links, 3, 3))
        P = np.zeros((n, self.num_links, 3))
        R[:, 0], P[:, 0] = Rr, root_pos
        for i, l in enumerate(self.links[1:], start=1):
            Ro, po = l.origin.R, l.origin.p
            Rp_, pp_ = l.post.R, l.post.p
            if l.joint is None:
                Rj = np.broadcast_to(np.eye(3), (n, 3, 3))
                pj = np.zeros((n, 3))
            else:
                jv = qf[:, self.link_joint[i]]
                if self.joints[self.link_joint[i]].type == "revolute":
                    Rj = _axis_angle_mats(l.axis, jv)
                    pj = np.zeros((n, 3))
                else:
                    Rj = np.broadcast_to(np.eye(3), (n, 3, 3))
                    pj = jv[:, None] * l.axis
            # local = origin * joint * post
            R_loc = Ro @ Rj @ Rp_
            p_loc = po + np.einsum("ij,nj->ni", Ro, pj + np.einsum("nij,j->ni", Rj, pp_))
            R[:, i] = R[:, l.parent] @ R_loc
            P[:, i] = P[:, l.parent] + np.einsum("nij,nj->ni", R[:, l.parent], p_loc)
        return R, P

    def points_numpy(self, root_pos, root_quat, q, kind: str | None = None):
        """World positions and normals of the annotated points (all, or one kind of POINT_KINDS)."""
        R, P = self.fk_numpy(root_pos, root_quat, q)
        ps = self.points
        sl = self.point_slices[kind] if kind else slice(None)
        link, pos, nrm = ps.link[sl], ps.pos[sl], ps.normal[sl]
        x = np.einsum("nlij,lj->nli", R[:, link], pos) + P[:, link]
        nw = np.einsum("nlij,lj->nli", R[:, link], nrm)
        return x, nw

    def to_device(self, device=None):
        """Copy to a Warp device (see :class:`cordex_warp.kernels.fk.HandArrays`)."""
        from ..kernels.fk import HandArrays

        return HandArrays.from_model(self, device)

    def summary(self) -> dict:
        """A JSON-friendly description (what ``cordex hands show --json`` prints)."""
        jmap = {j.name: j for j in self.joints}
        joints = []
        for j in self.joints:
            joints.append(
                {
                    "name": j.name,
                    "type": j.type,
                    "lower": j.lower,
                    "upper": j.upper,
                    "actuated": j.name in self.actuated,
                    "mimic": None if j.mimic is None else {"joint": j.mimic, "multiplier": j.multiplier, "offset": j.offset},
                    "link": self.links[[l.joint for l in self.links].index(j.name)].name,
                }
            )
        tips = {}
        for i, f in enumerate(self.fingers):
            tips[f] = {"link": self.links[self.fingertips.link[i]].name, "position": self.fingertips.pos[i].round(6).tolist()}
        return {
            "name": self.name,
            "description": self.description,
            "source": self.source,
            "dof": self.dof,
            "num_joints": len(self.joints),
            "num_links": self.num_links,
            "actuated": list(self.actuated),
            "joints": joints,
            "fingers": list(self.fingers),
            "fingertips": tips,
            "points": {
                "contact_candidates": len(self.contacts),
                "aux": len(self.aux),
                "self_penetration_spheres": len(self.spheres),
                "self_collision_pairs": int(len(self.self_collision_pairs)),
            },
            "geoms": {k: sum(1 for g in self.geoms if g.kind == k) for k in ("capsule", "box", "sphere")},
            "open_pose": self.open_pose.round(6).tolist(),
            "close_direction": self.close_direction.round(6).tolist(),
            # the closing joints the verifier's squeeze holds (they swing a finger sideways to its pads)
            "squeeze_held": [n for n, c, p in zip(self.actuated, self.close_direction, self.squeeze_joints) if c and not p],
            "mimic_couplings": sum(1 for j in jmap.values() if j.mimic is not None),
        }


def _axis_angle_mats(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: (N, 3, 3) rotations about a fixed unit axis by angles (N,)."""
    k = np.asarray(axis, dtype=np.float64)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)
