"""Verify: grasps checked in a batched Newton simulation, and the resumable verification job.

The model (Newton's ``Model`` built once per object and batch size, reused for every batch) has
one world per grasp (``mode="sequence"``: the six pushes one after the other, as in D(R,O)'s
check) or one world per grasp and direction (``mode="parallel"``: each push starts from the
closed grasp). Each world holds the hand with its palm fixed at the world origin (so all worlds
share one static model) and the object as a free body placed at the inverse of the grasp's root
pose; gravity is off, so this frame is as good as the object's. The solver is Newton's
``SolverMuJoCo`` (MuJoCo Warp backend) with Newton's collision pipeline, the step recorded as a
CUDA graph on GPUs.

Protocol (defaults: D(R,O)'s Isaac Gym check, see ``../shared/REFERENCE.md``): joints PD-driven
(ke 1000, kd 200), friction 3; start 25 % opened towards the hand's open pose, close for 100 steps
towards a target 15 % past the grasp (away from the open pose), both along the closing joints only
(those with a non-zero closing direction: abduction and thumb rotation stay at the grasp's values); then a force of 0.5 x object mass
(N) on the object's centre of mass along +x, +y, +z, -x, -y, -z of the object's frame, 100 steps
each; dt 1/100 with 2 substeps; MuJoCo's impratio 20 (its default, 1, lets held objects slip
out of grasps that D(R,O)'s PhysX check would keep). Stable if the object's displacement from its pose after closing
stays under 2 cm in every direction (rotation reported, optional threshold). Functional if every
designated finger (its distal and middle links) is within ``functional_epsilon`` (1 mm) of the
functional region after closing. Avoidance contact if any hand primitive comes within
``avoid_margin`` (1 mm) of an avoidance region after closing or after any push. Success =
stable and functional and no avoidance contact and an initial penetration within
``max_penetration`` (3 mm; ``None`` reports it without judging, as D(R,O)). Initial penetration,
at the grasp pose as given, both ways: the deepest object surface sample inside a hand primitive
and the deepest point of a hand primitive inside the object (its core points against the object
mesh, winding-number sign).

Results file (``.npz``, readable with NumPy alone): ``meta`` (JSON: format "cordex-verify",
version, protocol, directions, hand, fingers, grasp file and its SHA-256, objects), and per grasp
``grasp_index``, ``success``, ``stable``, ``functional``, ``avoid_contact`` (bool),
``displacement`` (N, 6) m and ``rotation`` (N, 6) degrees per direction (``meta.directions``
order), ``penetration`` (N,) m, ``finger_distance`` (N, F) m of each hand finger to the
functional region after closing (NaN without one), ``avoid_distance`` (N,) m (closest approach
of the hand to an avoidance region, NaN without one), ``failure`` (N,) str ("" on success).

Recordings (``.npz``): ``time`` (T,), ``link_pose`` (T, L, 7) and ``object_pose`` (T, 7), pos +
wxyz in the object's initial frame (the grasp set's frame), ``hand`` and ``object`` (path
relative to the recording); ``cordex view`` plays them back.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass

import numpy as np
import warp as wp

from .errors import CordexError
from .geometry import object_mesh, surface_samples
from .npz_io import atomic_savez, load_npz_with_meta

FORMAT, VERSION = "cordex-verify", 1
DIRECTIONS = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
SET_FUNCTIONAL, SET_AVOID, SET_SURFACE = 0, 1, 2
RESULT_ARRAYS = ("grasp_index", "success", "stable", "functional", "avoid_contact", "displacement", "rotation",
                 "penetration", "finger_distance", "avoid_distance", "failure")


@dataclass
class VerifyConfig:
    """The verification protocol; every field is written into each results file."""

    mode: str = "sequence"  # "sequence": one world per grasp; "parallel": one per grasp and direction
    backend: str = "warp"  # "warp": MuJoCo Warp + Newton contacts; "mujoco_cpu": MuJoCo C, its own contacts (1 world)
    directions: tuple = ("+x", "+y", "+z", "-x", "-y", "-z")
    dt: float = 0.01  # s per step
    substeps: int = 2
    close_steps: int = 100
    push_steps: int = 100
    open_fraction: float = 0.25  # start this far from the grasp towards the open pose
    squeeze_fraction: float = 0.15  # drive target this far past the grasp, away from the open pose
    force_scale: float = 0.5  # push force in N per kg of object mass
    max_displacement: float = 0.02  # m
    max_rotation_deg: float | None = None  # None: rotation is reported, not judged
    # m; None: reported, not judged (as D(R,O)). A hand that starts deeper than 3 mm (about 40 % of
    # the thinnest fingertip's radius) passes through the object rather than touching it: such
    # starts trap the object in the simulation (opened hands then "hold" it; benchmarks/NOTES_verify.md)
    max_penetration: float | None = 0.003
    functional_epsilon: float = 0.001  # m
    avoid_margin: float = 0.001  # m
    ke: float = 1000.0  # joint drive stiffness, N m / rad
    kd: float = 200.0  # joint drive damping, N m s / rad
    armature: float = 0.01  # kg m^2 added to every hand joint (keeps stiff drives stable)
    effort_limit: float | None = None  # N m, the most a joint drive can exert; None: unlimited (as D(R,O))
    friction: float = 3.0
    contact_ke: float = 2500.0  # N/m, shape contact stiffness (MuJoCo solref via Newton's conversion)
    contact_kd: float = 100.0  # N s/m, shape contact damping
    contact_gap: float = 0.0  # m, contacts are detected this far before touching
    solver_iterations: int = 20
    ls_iterations: int = 10
    cone: str = "elliptic"
    impratio: float = 20.0  # MuJoCo frictional-to-normal impedance ratio: higher is stiffer friction, less slip (1 slips grasps)
    integrator: str = "implicitfast"
    contacts_per_world: int = 128
    region_samples: int = 1024  # surface samples per region for the proximity checks
    seed: int = 0

    def __post_init__(self):
        self.directions = tuple(self.directions)
        where = "verification protocol"
        if self.mode not in ("sequence", "parallel"):
            raise CordexError(where, f"mode must be 'sequence' or 'parallel', got '{self.mode}'")
        if self.backend not in ("warp", "mujoco_cpu"):
            raise CordexError(where, f"backend must be 'warp' or 'mujoco_cpu', got '{self.backend}'")
        bad = [d for d in self.directions if d not in DIRECTIONS]
        if bad or not self.directions:
            raise CordexError(where, f"directions must be among {list(DIRECTIONS)}, got {list(self.directions)}")
        for k in ("dt", "max_displacement", "functional_epsilon", "ke"):
            if not getattr(self, k) > 0:
                raise CordexError(where, f"{k} must be > 0")
        for k in ("substeps", "close_steps", "push_steps", "region_samples", "contacts_per_world", "solver_iterations"):
            if int(getattr(self, k)) < 1:
                raise CordexError(where, f"{k} must be >= 1")
        if self.force_scale < 0 or self.open_fraction < 0 or self.kd < 0 or self.friction < 0:
            raise CordexError(where, "force_scale, open_fraction, kd and friction must be >= 0")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["directions"] = list(self.directions)
        return d


# ----------------------------------------------------------------------------------- model
@dataclass
class _Tables:
    """Host-side index maps between the hand model and one Newton world."""

    bodies_per_world: int
    coords_per_world: int
    link_body: np.ndarray  # (L,) body index within a world of each hand link
    joint_coord: np.ndarray  # (J,) coordinate index within a world of each hand joint
    object_body: int
    object_coord: int  # first coordinate of the object's free joint
    template_q: np.ndarray  # (coords_per_world,)


def _finger_links(hand) -> list[set]:
    """Links of each finger that count for the functional check: the fingertip's link and its parent."""
    out = []
    for f in range(len(hand.fingers)):
        tip = int(hand.fingertips.link[f])
        links = {tip}
        if hand.link_parent[tip] > 0:
            links.add(int(hand.link_parent[tip]))
        out.append(links)
    return out


def _region_samples(asset, n: int, seed: int):
    """Object-frame surface samples of the functional region, the avoidance region and the whole surface."""
    pos, sets = [], []
    for k, mask in ((SET_FUNCTIONAL, asset.region_mask("functional")), (SET_AVOID, asset.region_mask("avoid")),
                    (SET_SURFACE, None)):
        if mask is not None and not mask.any():
            continue
        p, _, _ = surface_samples(asset.vertices, asset.faces, n, seed + k, oversample=4, face_mask=mask)
        pos.append(p)
        sets.append(np.full(len(p), k, np.int32))
    return np.concatenate(pos), np.concatenate(sets)


class Verifier:
    """A batched Newton verification model for one hand, one object and a fixed number of grasps.

    Build once, call :meth:`run` for every batch of up to ``num_grasps`` grasps (shorter batches
    are padded; padding never changes the other worlds' results).
    """

    def __init__(self, hand, hand_usd: str, object_usd: str, asset, num_grasps: int, cfg: VerifyConfig | None = None,
                 device=None):
        import newton

        self.cfg = cfg = cfg or VerifyConfig()
        self.hand, self.asset = hand, asset
        self.device = wp.get_device(device)
        self.num_grasps = int(num_grasps)
        self.num_dirs = len(cfg.directions)
        self.worlds = self.num_grasps * (self.num_dirs if cfg.mode == "parallel" else 1)
        if self.num_grasps < 1:
            raise CordexError("verify", "need at least one grasp per batch")
        if asset.mass <= 0:
            raise CordexError(object_usd, "object has no mass")

        tb = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        newton.solvers.SolverMuJoCo.register_custom_attributes(tb)
        try:
            tb.add_usd(hand_usd, floating=False)
        except Exception as e:
            raise CordexError(hand_usd, f"Newton could not load the hand ({str(e).splitlines()[0][:200]})") from None
        nh_bodies, nh_joints = tb.body_count, tb.joint_count
        try:
            tb.add_usd(object_usd)
        except Exception as e:
            raise CordexError(object_usd, f"Newton could not load the object ({str(e).splitlines()[0][:200]})") from None
        if tb.body_count != nh_bodies + 1 or tb.joint_type[-1] != newton.JointType.FREE:
            raise CordexError(object_usd, "expected one free rigid body")
        self.tables = self._tables(tb, nh_bodies, nh_joints)
        for j in range(nh_joints):
            if tb.joint_type[j] in (newton.JointType.REVOLUTE, newton.JointType.PRISMATIC):
                d = tb.joint_qd_start[j]
                tb.joint_target_ke[d], tb.joint_target_kd[d], tb.joint_armature[d] = cfg.ke, cfg.kd, cfg.armature
                if cfg.effort_limit is not None:
                    tb.joint_effort_limit[d] = cfg.effort_limit
        for s in range(tb.shape_count):
            tb.shape_material_mu[s] = cfg.friction
            tb.shape_material_ke[s], tb.shape_material_kd[s] = cfg.contact_ke, cfg.contact_kd
            tb.shape_gap[s] = cfg.contact_gap
        b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        b.replicate(tb, self.worlds)
        self.model = m = b.finalize(device=self.device)
        cpu = cfg.backend == "mujoco_cpu"
        if cpu and self.worlds != 1:
            raise CordexError("verify", "the mujoco_cpu backend simulates one world: use batches of one grasp")
        self.solver = newton.solvers.SolverMuJoCo(
            m, use_mujoco_contacts=cpu, use_mujoco_cpu=cpu, solver="newton", integrator=cfg.integrator, cone=cfg.cone,
            iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations, impratio=cfg.impratio,
            nconmax=cfg.contacts_per_world,
            njmax=4 * cfg.contacts_per_world)
        opt = getattr(getattr(self.solver, "mjw_model", None), "opt", None)
        if opt is not None and hasattr(opt, "warn_overflow"):  # an unconverged line search is not an error here
            try:
                import mujoco_warp as mjw

                opt.warn_overflow &= ~int(mjw.OverflowType.LS_ITERATIONS)
            except (ImportError, AttributeError, TypeError):
                pass
        self.pipeline = None if cpu else newton.CollisionPipeline(m, deterministic=True)
        self.contacts = None if cpu else self.pipeline.contacts()
        self.states = [m.state(), m.state()]
        self.scratch = m.state()
        self.control = m.control()
        self.force = wp.zeros(self.worlds, dtype=wp.vec3, device=self.device)
        self.object_mass = float(m.body_mass.numpy()[self.tables.object_body])
        self._geoms = self._geom_tables()
        p, s = _region_samples(asset, cfg.region_samples, cfg.seed)
        self.has_set = [bool((s == k).any()) for k in range(3)]
        self._samples = {"pos": wp.array(p.astype(np.float32), dtype=wp.vec3, device=self.device),
                         "set": wp.array(s, dtype=wp.int32, device=self.device)}
        self._mesh = object_mesh(asset, self.device)
        self._graph = None

    # ---------------------------------------------------------------- set-up
    def _tables(self, tb, nh_bodies: int, nh_joints: int) -> _Tables:
        from .scenes.usd_io import prim_name

        h = self.hand
        body_of = {lbl.rsplit("/", 1)[-1]: i for i, lbl in enumerate(tb.body_label[:nh_bodies])}
        joint_of = {lbl.rsplit("/", 1)[-1]: i for i, lbl in enumerate(tb.joint_label[:nh_joints])}
        try:
            link_body = np.array([body_of[prim_name(l.name)] for l in h.links], np.int32)
        except KeyError as e:
            raise CordexError("hand USD", f"has no body for link {e} of hand '{h.name}'") from None
        try:
            joint_coord = np.array([tb.joint_q_start[joint_of[prim_name(j.name)]] for j in h.joints], np.int32)
        except KeyError as e:
            raise CordexError("hand USD", f"has no joint {e} of hand '{h.name}'") from None
        return _Tables(bodies_per_world=tb.body_count, coords_per_world=len(tb.joint_q), link_body=link_body,
                       joint_coord=joint_coord, object_body=nh_bodies, object_coord=int(tb.joint_q_start[nh_joints]),
                       template_q=np.array(tb.joint_q, np.float64))

    def _geom_tables(self) -> dict:
        from .kernels.losses import geom_arrays

        h, dev = self.hand, self.device
        fl = _finger_links(h)
        group = [next((f for f, links in enumerate(fl) if g.link in links), -1) for g in h.geoms]
        ga = geom_arrays(h.geoms, dev)
        return {"body": wp.array(self.tables.link_body[[g.link for g in h.geoms]], dtype=wp.int32, device=dev),
                "kind": ga["kind"], "pose": ga["pose"], "size": ga["size"],
                "group": wp.array(np.array(group, np.int32), dtype=wp.int32, device=dev), "num_groups": len(h.fingers)}

    # ---------------------------------------------------------------- stepping
    def _step(self):
        from .kernels.proximity import push_forces

        s = self.states
        if self.pipeline is not None:
            self.pipeline.collide(s[0], self.contacts)
        n = self.cfg.substeps
        for i in range(n):
            src, dst = s[i % 2], s[(i + 1) % 2]
            push_forces(self.tables.bodies_per_world, self.tables.object_body, self.force, src.body_f)
            self.solver.step(src, dst, self.control, self.contacts, self.cfg.dt / n)
        if n % 2:
            s[0].assign(s[1])

    def _steps(self, k: int, on_step=None):
        if self._graph is None and self.device.is_cuda and on_step is None and self.pipeline is not None:
            with wp.ScopedCapture(device=self.device) as cap:  # records the step, does not run it
                self._step()
            self._graph = cap.graph
        for i in range(k):
            if self._graph is not None and on_step is None:
                wp.capture_launch(self._graph)
            else:
                self._step()
            if on_step is not None:
                on_step(i)

    # ---------------------------------------------------------------- one batch
    def _world_q(self, root_pos, root_quat, q_full):
        """(worlds, coords) joint coordinates with the hand at q_full and the object at inv(root pose)."""
        from .transforms import quat_conj, quat_rotate, wxyz_to_xyzw

        t, n = self.tables, len(q_full)
        Q = np.tile(t.template_q, (n, 1))
        Q[:, t.joint_coord] = q_full
        iq = quat_conj(np.asarray(root_quat, np.float64))
        Q[:, t.object_coord:t.object_coord + 3] = -quat_rotate(iq, np.asarray(root_pos, np.float64))
        Q[:, t.object_coord + 3:t.object_coord + 7] = wxyz_to_xyzw(iq)
        return Q

    def _proximity(self, state) -> np.ndarray:
        from .kernels.proximity import region_proximity

        d = region_proximity(self._geoms, self._samples, self.tables.bodies_per_world, self.tables.object_body,
                             state.body_q, self.worlds, 3)
        return d.numpy()

    def _hand_in_object(self, state) -> np.ndarray:
        from .kernels.proximity import hand_in_object_depth

        return hand_in_object_depth(self._mesh.id, self._geoms, self.tables.bodies_per_world, self.tables.object_body,
                                    state.body_q, self.worlds).numpy()

    def _object_pose(self, state) -> np.ndarray:
        bq = state.body_q.numpy().reshape(self.worlds, self.tables.bodies_per_world, 7)
        return bq[:, self.tables.object_body].astype(np.float64)

    def run(self, root_pos, root_quat, q, record: list[int] | None = None) -> dict:
        """Verify up to ``num_grasps`` grasps (object-frame root poses, wxyz; actuated joint angles).

        Returns per-grasp arrays (see the module docstring) and, for grasps listed in ``record``
        (indices into this batch), their recordings under ``"recordings"``.
        """
        import newton

        from .transforms import quat_conj, quat_mul, quat_rotate, xyzw_to_wxyz

        cfg, h, t = self.cfg, self.hand, self.tables
        n = len(q)
        if not 1 <= n <= self.num_grasps:
            raise CordexError("verify", f"batch of {n} grasps for a model of {self.num_grasps}")
        pad = self.num_grasps - n
        rp = np.concatenate([root_pos, np.repeat(root_pos[-1:], pad, 0)])
        rq = np.concatenate([root_quat, np.repeat(root_quat[-1:], pad, 0)])
        qa = h.check_q(np.concatenate([q, np.repeat(q[-1:], pad, 0)]))
        rq = rq / np.linalg.norm(rq, axis=1, keepdims=True)
        rep = self.num_dirs if cfg.mode == "parallel" else 1
        rp, rq, qa = (np.repeat(a, rep, 0) for a in (rp, rq, qa))
        W = self.worlds
        # opening and squeezing move only the closing joints (non-zero closing direction)
        closing = (h.close_direction != 0).astype(np.float64)
        q_open = h.open_pose[None] * closing + qa * (1.0 - closing)
        q_grasp = h.full_q(qa)
        q_start = h.full_q(np.clip(qa + cfg.open_fraction * (q_open - qa), h.lower, h.upper))
        q_target = h.full_q(np.clip(qa + cfg.squeeze_fraction * (qa - q_open), h.lower, h.upper))
        m, s0 = self.model, self.states[0]

        # initial penetration at the grasp as given
        Qg = self._world_q(rp, rq, q_grasp)
        self.scratch.joint_q.assign(Qg.reshape(-1).astype(np.float32))
        newton.eval_fk(m, self.scratch.joint_q, self.scratch.joint_qd, self.scratch)
        # both ways; the hand-in-object depth is >= 0
        pen = np.maximum(-self._proximity(self.scratch)[:, SET_SURFACE, -1], self._hand_in_object(self.scratch))

        # reset: opened hand, object at rest, drive targets, solver warm start
        Q0 = self._world_q(rp, rq, q_start)
        for st in self.states:
            st.joint_q.assign(Q0.reshape(-1).astype(np.float32))
            st.joint_qd.zero_()
            newton.eval_fk(m, st.joint_q, st.joint_qd, st)
        T = np.tile(t.template_q, (W, 1))
        T[:, t.joint_coord] = q_target
        self.control.joint_target_q.assign(T.reshape(-1).astype(np.float32))
        warm = getattr(getattr(self.solver, "mjw_data", None), "qacc_warmstart", None)
        if warm is not None:
            warm.zero_()
        self.force.zero_()

        rec_worlds = sorted({int(i) * rep for i in (record or [])})
        frames = {w: [] for w in rec_worlds}

        def on_step(_i=None):
            bq = s0.body_q.numpy().reshape(W, t.bodies_per_world, 7)
            for w in rec_worlds:
                frames[w].append(bq[w].copy())

        hook = on_step if rec_worlds else None
        if hook:
            on_step()
        self._steps(cfg.close_steps, hook)
        closed = self._object_pose(s0)
        prox = self._proximity(s0)
        finger_d = prox[:, SET_FUNCTIONAL, :-1].astype(np.float64)
        avoid_d = prox[:, SET_AVOID, -1].astype(np.float64)
        disp = np.zeros((W, self.num_dirs))
        rot = np.zeros((W, self.num_dirs))
        R0 = quat_conj(xyzw_to_wxyz(closed[:, 3:7]))  # inverse of the closed orientation
        inv_rq = quat_conj(rq)
        force_dirs = np.array([DIRECTIONS[d] for d in cfg.directions], np.float64)
        # object axes at the start are the grasp frame's: world force = R(inv(root_quat)) @ e
        magnitude = cfg.force_scale * self.object_mass
        phases = [None] if cfg.mode == "parallel" else range(self.num_dirs)
        for k in phases:
            if k is None:
                e = force_dirs[np.arange(W) % self.num_dirs]
            else:
                e = np.repeat(force_dirs[k:k + 1], W, 0)
            self.force.assign((quat_rotate(inv_rq, e) * magnitude).astype(np.float32))
            self._steps(cfg.push_steps, hook)
            pose = self._object_pose(s0)
            dpos = np.linalg.norm(pose[:, :3] - closed[:, :3], axis=1)
            dq = quat_mul(xyzw_to_wxyz(pose[:, 3:7]), R0)
            ang = np.degrees(2 * np.arccos(np.clip(np.abs(dq[:, 0]), 0.0, 1.0)))
            col = np.arange(W) % self.num_dirs if k is None else np.full(W, k)  # each world's direction
            disp[np.arange(W), col], rot[np.arange(W), col] = dpos, ang
            avoid_d = np.minimum(avoid_d, self._proximity(s0)[:, SET_AVOID, -1])
        self.force.zero_()

        if cfg.mode == "parallel":  # gather the directions of each grasp; checks from its first world
            idx = np.arange(self.num_grasps) * rep
            disp = np.stack([disp[idx + c, c] for c in range(self.num_dirs)], 1)
            rot = np.stack([rot[idx + c, c] for c in range(self.num_dirs)], 1)
            avoid_d = avoid_d.reshape(self.num_grasps, rep).min(1)
            finger_d, pen = finger_d[idx], pen[idx]
        out = self._judge(disp[:n], rot[:n], pen[:n], finger_d[:n], avoid_d[:n])
        if rec_worlds:
            out["recordings"] = {w // rep: self._recording(np.array(frames[w]), rp[w], rq[w]) for w in rec_worlds}
        return out

    def _judge(self, disp, rot, pen, finger_d, avoid_d) -> dict:
        cfg, h = self.cfg, self.hand
        n = len(disp)
        # per direction: moved too far (NaN counts as too far) or, if judged, turned too far
        bad_dir = ~(disp < cfg.max_displacement)
        if cfg.max_rotation_deg is not None:
            bad_dir |= ~(rot < cfg.max_rotation_deg)
        stable = ~bad_dir.any(axis=1)
        fingers = list(h.fingers)
        designated = [fingers.index(f) for f in self.asset.designated_fingers if f in fingers]
        if self.has_set[SET_FUNCTIONAL]:
            finger_d = np.where(finger_d > 1e5, np.nan, finger_d)
        else:
            finger_d = np.full_like(finger_d, np.nan)
        far = ~(finger_d[:, designated] <= cfg.functional_epsilon)  # (n, designated)
        functional = ~far.any(axis=1) if self.has_set[SET_FUNCTIONAL] else np.ones(n, bool)
        if self.has_set[SET_AVOID]:
            avoid = avoid_d <= cfg.avoid_margin
        else:
            avoid_d, avoid = np.full(n, np.nan), np.zeros(n, bool)
        pen_ok = np.ones(n, bool) if cfg.max_penetration is None else pen <= cfg.max_penetration
        failure = []
        for i in range(n):
            why = []
            if not stable[i]:
                why.append("unstable:" + ",".join(d for c, d in enumerate(cfg.directions) if bad_dir[i, c]))
            if not functional[i]:
                why.append("not_functional:" + ",".join(fingers[f] for j, f in enumerate(designated) if far[i, j]))
            if avoid[i]:
                why.append("avoid_contact")
            if not pen_ok[i]:
                why.append("penetration")
            failure.append(";".join(why))
        return {"success": stable & functional & ~avoid & pen_ok, "stable": stable, "functional": functional, "avoid_contact": avoid,
                "displacement": disp, "rotation": rot, "penetration": pen.astype(np.float64), "finger_distance": finger_d,
                "avoid_distance": avoid_d.astype(np.float64), "failure": np.array(failure, dtype="<U96")}

    def _recording(self, frames: np.ndarray, rp, rq) -> dict:
        """Frames (T, bodies, 7 xyzw) of one world, in the grasp's object frame (pos + wxyz)."""
        from .transforms import quat_mul, quat_rotate, xyzw_to_wxyz

        t = self.tables
        T = len(frames)
        pos, quat = frames[..., :3].astype(np.float64), xyzw_to_wxyz(frames[..., 3:7]).astype(np.float64)
        # world (hand frame) -> object's initial frame: x_o = R(rq) x_w + rp
        rqb = np.broadcast_to(rq, quat.shape)
        pos_o = quat_rotate(rqb.reshape(-1, 4), pos.reshape(-1, 3)).reshape(pos.shape) + rp
        quat_o = quat_mul(rqb.reshape(-1, 4), quat.reshape(-1, 4)).reshape(quat.shape)
        pose = np.concatenate([pos_o, quat_o], -1)
        return {"time": np.arange(T) * self.cfg.dt, "link_pose": pose[:, t.link_body], "object_pose": pose[:, t.object_body]}


# ----------------------------------------------------------------------------------- job
def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _resolve_hand(meta: dict, hand_arg: str | None, grasps_path: str):
    from .hands import BUILTIN, load_hand

    name = meta.get("hand")
    if hand_arg is not None:
        h = load_hand(hand_arg)
        if name and h.name != name:
            raise CordexError(grasps_path, f"grasps are for hand '{name}', not '{h.name}'")
        return h, (None if hand_arg in BUILTIN else hand_arg)
    src = meta.get("hand_source", "builtin")
    if name in BUILTIN and src == "builtin":
        return load_hand(name), None
    if src and os.path.exists(src):
        return load_hand(src), (src if src.endswith((".usd", ".usda", ".usdc")) else None)
    raise CordexError(grasps_path, f"hand '{name}' is not built in and its source '{src}' is missing; pass --hand")


def _batches(object_index: np.ndarray, batch: int) -> list[tuple[int, np.ndarray]]:
    """(object, grasp indices) batches of at most ``batch`` grasps, one object each, in a fixed order."""
    out = []
    for o in np.unique(object_index):
        idx = np.nonzero(object_index == o)[0]
        out += [(int(o), idx[i:i + batch]) for i in range(0, len(idx), batch)]
    return out


def default_batch(device) -> int:
    return 4096 if wp.get_device(device).is_cuda else 8


def verify_grasp_set(grasps_path: str, out: str, cfg: VerifyConfig | None = None, device=None, batch: int | None = None,
                     hand: str | None = None, record: list[int] | None = None, restart: bool = False,
                     progress=None) -> dict:
    """Verify every grasp of a grasp set into the results file ``out`` (.npz), resumably.

    Finished batches are kept in ``<out>.parts/`` (each written atomically) until every batch is
    done; a killed run picks up there; the results file appears, whole, at the end.
    """
    from .grasps import load_grasps
    from .hands import export_hand
    from .hands.formats import write_text_atomic
    from .scenes.object_usd import read_object_usd
    from .warp_setup import init_warp

    device = init_warp(device)
    cfg = cfg or VerifyConfig()
    if not out.endswith(".npz"):
        raise CordexError(out, "results are .npz files")
    meta, arr = load_grasps(grasps_path)
    h, hand_usd = _resolve_hand(meta, hand, grasps_path)
    if arr["q"].shape[1] != h.dof:
        raise CordexError(grasps_path, f"grasps have {arr['q'].shape[1]} joints, hand '{h.name}' has {h.dof}")
    if meta.get("actuated") and list(meta["actuated"]) != list(h.actuated):
        raise CordexError(grasps_path, f"joint names {meta['actuated']} do not match hand '{h.name}' {list(h.actuated)}")
    n = len(arr["q"])
    if n == 0:
        raise CordexError(grasps_path, "holds no grasps")
    norms = np.linalg.norm(arr["root_quat"], axis=1)
    if np.any(norms < 1e-6):
        raise CordexError(grasps_path, f"grasp {int(np.argmin(norms))} has a zero root quaternion")
    objects = meta.get("objects", [])
    oi = arr["object_index"].astype(np.int64)
    if oi.min() < 0 or oi.max() >= len(objects):
        raise CordexError(grasps_path, f"object_index out of range for {len(objects)} objects")
    assets = {}
    for o in np.unique(oi):
        p = objects[o].get("path")
        if not p or not os.path.exists(p):
            raise CordexError(grasps_path, f"object file of object {o} ('{p}') is missing")
        assets[int(o)] = read_object_usd(p)
    batch = int(batch or default_batch(device))
    if batch < 1:
        raise CordexError(f"--batch {batch}", "must be >= 1")
    rec = sorted(set(int(i) for i in (record or [])))
    if rec and (rec[0] < 0 or rec[-1] >= n):
        raise CordexError(f"--record {rec}", f"out of range: the grasp set holds {n} grasps")

    parts = out + ".parts"
    job = {"format": FORMAT, "version": VERSION, "grasps": os.path.abspath(grasps_path), "sha256": _sha256(grasps_path),
           "hand": h.name, "protocol": cfg.to_dict(), "batch": batch}
    job_path = os.path.join(parts, "job.json")
    if os.path.exists(job_path) and not restart:
        try:
            old = json.load(open(job_path))
        except (json.JSONDecodeError, OSError):
            raise CordexError(job_path, "corrupt job file; rerun with --restart") from None
        if old != job:
            raise CordexError(out, "a run with other grasps or settings is in progress there; rerun with --restart or "
                                   "pick another --out")
    elif restart and os.path.isdir(parts):
        for f in os.listdir(parts):
            os.remove(os.path.join(parts, f))
    os.makedirs(parts, exist_ok=True)
    write_text_atomic(job_path, json.dumps(job, indent=1))
    if hand_usd is None:
        hand_usd = os.path.join(parts, f"{h.name}.usda")
        if not os.path.exists(hand_usd):
            export_hand(h, "usd", hand_usd)

    batches = _batches(oi, batch)
    v, v_key = None, None  # one model alive at a time
    t_sim, simulated, reused = 0.0, 0, 0
    rec_dir = os.path.splitext(out)[0] + ".recordings"
    for b, (o, idx) in enumerate(batches):
        part = os.path.join(parts, f"batch_{b:05d}.npz")
        want_rec = [i for i in rec if i in set(idx.tolist())]
        if os.path.exists(part) and all(os.path.exists(os.path.join(rec_dir, f"grasp_{i:05d}.npz")) for i in want_rec):
            try:
                with np.load(part) as z:
                    ok = z["grasp_index"].tolist() == idx.tolist()
            except Exception:
                ok = False
            if ok:
                reused += len(idx)
                if progress:
                    progress(b + 1, len(batches), simulated + reused, n, None)
                continue
        size = min(batch, int(np.sum(oi == o)))
        key = (o, size)
        if key != v_key:
            v, v_key = Verifier(h, hand_usd, objects[o]["path"], assets[o], size, cfg, device), key
        t = time.perf_counter()
        res = v.run(arr["root_pos"][idx], arr["root_quat"][idx], arr["q"][idx],
                    record=[int(np.nonzero(idx == i)[0][0]) for i in want_rec])
        dt = time.perf_counter() - t
        t_sim += dt
        simulated += len(idx)
        for j, recd in res.pop("recordings", {}).items():
            gi = int(idx[j])
            path = os.path.join(rec_dir, f"grasp_{gi:05d}.npz")
            os.makedirs(rec_dir, exist_ok=True)
            atomic_savez(path, hand=np.array(h.name), grasp_index=np.array(gi),
                         object=np.array(os.path.relpath(objects[o]["path"], rec_dir)), **recd)
        atomic_savez(part, grasp_index=idx.astype(np.int64), **res)
        if progress:
            progress(b + 1, len(batches), simulated + reused, n, len(idx) / max(dt, 1e-9))

    merged = {k: [] for k in RESULT_ARRAYS}
    for b in range(len(batches)):
        with np.load(os.path.join(parts, f"batch_{b:05d}.npz")) as z:
            for k in RESULT_ARRAYS:
                merged[k].append(z[k])
    res = {k: np.concatenate(v) for k, v in merged.items()}
    order = np.argsort(res["grasp_index"], kind="stable")
    res = {k: v[order] for k, v in res.items()}
    if not np.array_equal(res["grasp_index"], np.arange(n)):
        raise CordexError(parts, "finished batches do not cover the grasp set; rerun with --restart")
    rmeta = {"format": FORMAT, "version": VERSION, "protocol": cfg.to_dict(), "directions": list(cfg.directions),
             "hand": h.name, "fingers": list(h.fingers), "grasps": os.path.relpath(os.path.abspath(grasps_path),
                                                                                  os.path.dirname(os.path.abspath(out))),
             "sha256": job["sha256"], "objects": [{"name": ob.get("name"), "designated_fingers":
                                                   list(assets[i].designated_fingers) if i in assets else None}
                                                  for i, ob in enumerate(objects)]}
    atomic_savez(out, meta=np.array(json.dumps(rmeta)), **res)
    for f in os.listdir(parts):
        os.remove(os.path.join(parts, f))
    os.rmdir(parts)
    return {"grasps": n, "stable": int(res["stable"].sum()), "functional": int(res["functional"].sum()),
            "avoid_contact": int(res["avoid_contact"].sum()), "success": int(res["success"].sum()), "out": out,
            "simulated": simulated, "resumed": reused, "batches": len(batches), "device": str(device),
            "grasps_per_s": round(simulated / t_sim, 2) if t_sim > 0 else None,
            "recordings": [os.path.join(rec_dir, f"grasp_{i:05d}.npz") for i in rec]}


def load_results(path: str) -> tuple[dict, dict]:
    """(meta, arrays) of a verification results file."""
    return load_npz_with_meta(path, RESULT_ARRAYS, FORMAT, VERSION, "verification results")


__all__ = ["VerifyConfig", "Verifier", "verify_grasp_set", "load_results", "DIRECTIONS"]
