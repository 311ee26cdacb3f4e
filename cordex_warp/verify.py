"""Verify: grasps checked in a batched Newton simulation, and the resumable verification job.

The model (Newton's ``Model`` of one batch: :class:`MixedVerifier`, or :class:`Verifier` for
one object) has one world per grasp (``mode="sequence"``: the six pushes one after the other, as
in D(R,O)'s check) or one world per grasp and direction (``mode="parallel"``: each push starts
from the closed grasp). Each world holds the hand with its palm fixed at the world origin and its
grasp's object as a free body placed at the inverse of the grasp's root pose (gravity is off, so
this frame is as good as the object's); the worlds of a batch may hold different objects, each
with its own collision pieces, mass and inertia, push force, region samples and mesh. Worlds never
interact, so a grasp's results do not depend on the batch it was verified in (bit for bit on the
CPU). The solver is Newton's ``SolverMuJoCo`` (MuJoCo Warp backend) with Newton's collision
pipeline (contacts found once per step), the step recorded as a CUDA graph on GPUs;
``verify.backend=mujoco_warp`` keeps the batch but lets MuJoCo Warp find the contacts itself with
MuJoCo's collision functions, every substep, as MuJoCo C does (``mujoco_cpu``, one world: the
cross-check's reference, :mod:`cordex_warp.crosscheck`); its batches hold one object each.

The job (:func:`verify_grasp_set`, and the ``verify`` stage of ``cordex run``) cuts the grasps
into batches of ``verify.batch`` grasps (4096 on a GPU, 128 on the CPU) that span objects: a grasp
set's grasps in object order (:func:`verify_grasp_set`), or whole objects packed in id order
(:func:`verify_shards`, one results file per object); each batch is a shard of the job.

Protocol (defaults: D(R,O)'s Isaac Gym check, see ``../shared/REFERENCE.md``): joints PD-driven
(ke 1000, kd 200), friction 3; start 25 % opened towards the hand's open pose, close for 100 steps
towards a target 15 % past the grasp (away from the open pose), both along the closing joints that press
their pads only (``HandModel.squeeze_joints``: abduction, thumb rotation and the Shadow's THJ3, which swings
the thumb across the palm sideways to its pads, stay at the grasp's values; with
``open_clearance``, off by default, each finger opens only as far as it stays out of the object;
``closing=toward_object``, off by default, is D(R,O)'s own controller instead: every joint, each closing the
way that brings what it moves towards the object's centre, from 25 % of the way to its opening limit to a
target 15 % of the way to its closing limit, :func:`closing_ends`); then a force of 0.5 x object mass
(N) on the object's centre of mass along +x, +y, +z, -x, -y, -z of the object's frame, 100 steps
each; dt 1/100 with 2 substeps; MuJoCo's impratio 20 (its default, 1, lets held objects slip
out of grasps that D(R,O)'s PhysX check would keep). Stable if the object's displacement from its pose after closing
stays under 2 cm in every direction (rotation reported, optional threshold). Functional if every
designated finger (its distal and middle links) is within ``functional_epsilon`` (1 mm) of the
functional region after closing. Avoidance contact if any hand primitive comes within
``avoid_margin`` (1 mm) of an avoidance region after closing or after any push. Success =
stable and functional and no avoidance contact and an initial penetration within
``max_penetration`` (2 mm; ``None`` reports it without judging, as D(R,O)). Ejected if the object
ends a push farther from its closed pose than the pushes alone could carry a free object
(:func:`push_reach`) times ``EJECTION_SAFETY`` (2), and at least ``max_displacement``
(:func:`ejection_bound`; 0.5 m after the first push at the defaults): something other than the push
threw it, a contact blow-up, not a slip (a non-finite displacement, a diverged simulation, counts
too). With ``second_opinion`` (off by default) every grasp a batch accepts is re-simulated in MuJoCo C
(its own contacts, ``second_opinion_substeps`` per step, as ``cordex crosscheck``) and succeeds only if it
holds there too: the grasps both simulators accept. Ejected grasps are failures (they are unstable; ``failure`` adds "ejected:" and the
directions), and summaries count and flag them separately, naming the bound. Initial penetration,
at the grasp pose as given, both ways: the deepest object surface sample inside a hand primitive
and the deepest point of a hand primitive inside the object (its core points against the object
mesh, ray-cast parity sign).

Results file (``.npz``, readable with NumPy alone): ``meta`` (JSON: format "cordex-verify",
version, protocol, directions, hand, fingers, grasp file and its SHA-256, objects, ``ejection_bound``
(m per direction)), and per grasp ``grasp_index``, ``success``, ``stable``, ``functional``,
``avoid_contact``, ``ejected`` (bool),
``displacement`` (N, 6) m and ``rotation`` (N, 6) degrees per direction (``meta.directions``
order), ``penetration`` (N,) m, ``finger_distance`` (N, F) m of each hand finger to the
functional region after closing (NaN without one), ``avoid_distance`` (N,) m (closest approach
of the hand to an avoidance region, NaN without one), ``failure`` (N,) str ("" on success).
Version 1 files have no ``ejected``: it is derived on loading from their ``displacement`` and
recorded protocol (their ``failure`` stays as written, without "ejected"). Version 3 adds
``second_opinion`` (N,) int8: -1 not asked (off, or the batch rejected the grasp), 0 rejected by MuJoCo C
(``failure`` "second_opinion:unstable:..." or "second_opinion:ejected:..."), 1 accepted by both; older files
read as -1. Version 4 adds ``pushed`` (N, 6) bool, the directions pushed: with ``early_exit`` (on by default) a
grasp that moved (or, if judged, turned) too far in a push is pushed no more, since it can no longer be stable
or succeed; its later directions hold NaN displacement and rotation, its failure names the direction it failed
in, and ``ejected`` and ``avoid_contact`` see only the pushes made. Older files read as every direction pushed.
In sequence mode a batch's worlds are slots: a model of fewer worlds than grasps runs them in turn, a world
taking its object's next grasp as the last leaves it (where ``close_steps`` equals ``push_steps``, else once
every world is free; :meth:`MixedVerifier.run`). Verdicts and numbers do not depend on the batching, with one
exception: the contact buffers are shared by a batch's worlds, so which grasps an overflow fails depends on
which ran beside them (an early exit or other neighbours change that only where a buffer fills).
:meth:`MixedVerifier.run` also returns, not saved: ``start_opening`` (N, dof), the fraction each joint
started opened; ``grasp_finger_distance`` (N, F) m, each finger to the functional region at the grasp
as given, before any step, and ``functional_at_grasp`` (N,) bool, the functional check there (beside
``functional``, they tell a grasp that missed the region from one that reached it and lost it while
closing); ``closing_displacement`` (N,) m, how far the object moved while the hand closed (the pushes
are measured from where it ended).

Recordings (``.npz``): ``time`` (T,), ``link_pose`` (T, L, 7) and ``object_pose`` (T, 7), pos +
wxyz in the object's initial frame (the grasp set's frame), ``hand`` and ``object`` (path
relative to the recording); ``cordex view`` plays them back.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import warp as wp

from .config import Choice, setting, to_dict, validate
from .errors import CordexError
from .geometry import object_mesh, surface_samples
from .npz_io import atomic_savez, load_npz_with_meta

# 2: per-grasp ``ejected`` (version 1 files get it derived from their displacements on loading)
# 3: per-grasp ``second_opinion`` (older files: -1, none asked)
# 4: per-grasp and direction ``pushed`` (verify.early_exit; older files: every direction pushed)
FORMAT, VERSION = "cordex-verify", 4
DIRECTIONS = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1)}
SET_FUNCTIONAL, SET_AVOID, SET_SURFACE = 0, 1, 2
RESULT_ARRAYS = ("grasp_index", "success", "stable", "functional", "avoid_contact", "displacement", "rotation",
                 "penetration", "finger_distance", "avoid_distance", "failure", "ejected", "second_opinion", "pushed")
# what a grasp's second opinion (verify.second_opinion) said: not asked (the batch rejected it, or it was off),
# rejected (not held in MuJoCo C), accepted
OPINION_NONE, OPINION_REJECTED, OPINION_ACCEPTED = -1, 0, 1
# an object this many times farther than the pushes alone could carry it was thrown by something else
EJECTION_SAFETY = 2.0


class VerifyMode(Choice):
    SEQUENCE = "sequence"  # one world per grasp, the pushes in turn
    PARALLEL = "parallel"  # one world per grasp and direction


class Backend(Choice):
    WARP = "warp"  # MuJoCo Warp + Newton's collision pipeline, batched
    MUJOCO_CPU = "mujoco_cpu"  # MuJoCo C with its own contacts, one world
    MUJOCO_WARP = "mujoco_warp"  # MuJoCo Warp with its own contacts (MuJoCo's collision functions), batched


class Direction(Choice):
    PX, PY, PZ, NX, NY, NZ = "+x", "+y", "+z", "-x", "-y", "-z"


class Closing(Choice):
    # the closing joints that press their pads (HandModel.squeeze_joints: those with a closing direction but the
    # one that swings the Shadow's thumb across the palm), along the hand's closing directions: the start
    # open_fraction of the way to the open pose, the target squeeze_fraction of the grasp's distance from it past the grasp
    OPEN_POSE = "open_pose"
    # every joint, as D(R,O)'s controller: its closing sense the one that, at the grasp, brings the primitives it
    # moves towards the object's centre of mass; the start open_fraction of the way to the opening limit, the
    # target squeeze_fraction of the way to the closing limit
    TOWARD_OBJECT = "toward_object"


class Cone(Choice):
    ELLIPTIC = "elliptic"
    PYRAMIDAL = "pyramidal"


class Solver(Choice):
    NEWTON = "newton"
    CG = "cg"


class Integrator(Choice):
    IMPLICITFAST = "implicitfast"
    IMPLICIT = "implicit"
    EULER = "euler"


@dataclass(kw_only=True)
class VerifyConfig:
    """The verification protocol (``--set verify.KEY=VALUE``); every field is written into each results file."""

    SECTION: ClassVar[str] = "verify"
    mode: VerifyMode = setting(VerifyMode.SEQUENCE, choices=VerifyMode,
                               help="sequence: one world per grasp, pushes in turn; parallel: one world per grasp and direction")
    backend: Backend = setting(Backend.WARP, choices=Backend, cli=False,
                               help="warp: MuJoCo Warp + Newton's contacts (once per step); mujoco_warp: MuJoCo Warp with "
                                    "MuJoCo's own contacts (every substep); mujoco_cpu: MuJoCo C, its own contacts (1 world)")
    directions: tuple = setting(("+x", "+y", "+z", "-x", "-y", "-z"), items=Direction, cli=False,
                                help="push directions in the object's frame, in order")
    dt: float = setting(0.01, min=0, min_exclusive=True, cli=False, help="s per step")
    substeps: int = setting(2, min=1, cli=False, help="solver substeps per step")
    close_steps: int = setting(100, min=1, help="steps to close the hand")
    push_steps: int = setting(100, min=1, help="steps per push direction")
    closing: Closing = setting(Closing.OPEN_POSE, choices=Closing, cli=False,
                               help="which joints open and close, and how far: open_pose (the closing joints that "
                                    "press their pads, from the hand's open pose) or toward_object (every joint towards "
                                    "the object's centre, to its limits: D(R,O)'s controller)")
    open_fraction: float = setting(0.25, min=0, max=1, cli=False, help="start this far from the grasp towards the open pose "
                                   "(toward_object: towards each joint's opening limit)")
    # D(R,O) opens every closing joint by open_fraction; a finger whose back then enters the object
    # throws it before anything closes (benchmarks/NOTES_verify.md). With a clearance each finger opens
    # only as far as it stays out of the object (on a grid of open_steps fractions up to open_fraction)
    open_clearance: float | None = setting(None, min=0, cli=False,
                                           help="m: each finger's closing joints open (up to open_fraction) only as far as "
                                                "its primitives stay within this of their interpenetration at the grasp, on "
                                                "every step of the way (none: every closing joint opens open_fraction, as D(R,O))")
    open_steps: int = setting(8, min=1, cli=False, help="with open_clearance: the opening is tried at open_fraction x k / "
                              "open_steps, k = 1 .. open_steps (each a forward-kinematics and depth pass)")
    squeeze_fraction: float = setting(0.15, min=0, max=1, cli=False, help="drive target this far past the grasp, away from "
                                      "the open pose (toward_object: this fraction of the way to each joint's closing limit)")
    force_scale: float = setting(0.5, min=0, help="push force in N per kg of object mass")
    max_displacement: float = setting(0.02, min=0, min_exclusive=True, help="stability threshold, m")
    max_rotation_deg: float | None = setting(None, min=0, option="--max-rotation",
                                             help="optional rotation threshold, degrees (none: reported, not judged)")
    # A grasp that has failed a push can no longer be stable or succeed: simulating its other pushes only costs
    # (benchmarks/NOTES_verify.md, "Early exit")
    early_exit: bool = setting(True, cli=False, help="sequence mode: a grasp whose object moved (or, if judged, turned) too far "
                               "in a push is not pushed again (its world takes the next grasp, or its object is put out of the "
                               "hand's reach): its later directions are not measured (displacement and rotation NaN, pushed "
                               "false); verdicts as without, but ejected and avoid_contact see only the pushes made")
    # A hand that starts deeper than 2 mm (about a quarter of the thinnest fingertip's radius) passes through
    # the object rather than touching it: such starts trap the object in the simulation (opened hands then
    # "hold" it: two opened Inspire hands at 2.5 and 2.6 mm on the spray bottle's trigger, where 3 mm had been
    # the limit; 5 of 1,440 adapted grasps had succeeded from between 2 and 3 mm; benchmarks/NOTES_verify.md)
    max_penetration: float | None = setting(0.002, help="initial-penetration threshold, m, both ways (none or a negative "
                                            "value: reported, not judged, as D(R,O))")
    functional_epsilon: float = setting(0.001, min=0, min_exclusive=True, option="--epsilon", help="functional tolerance, m")
    avoid_margin: float = setting(0.001, min=0, cli=False, help="m: a hand this close to an avoidance region touches it")
    ke: float = setting(1000.0, min=0, min_exclusive=True, cli=False, help="joint drive stiffness, N m / rad")
    kd: float = setting(200.0, min=0, cli=False, help="joint drive damping, N m s / rad")
    armature: float = setting(0.01, min=0, cli=False, help="kg m^2 added to every hand joint (keeps stiff drives stable)")
    effort_limit: float | None = setting(None, min=0, cli=False, help="N m, the most a joint drive exerts (none: unlimited, as D(R,O))")
    friction: float = setting(3.0, min=0, cli=False, help="friction coefficient of every shape")
    contact_ke: float = setting(2500.0, min=0, cli=False, help="N/m, shape contact stiffness")
    contact_kd: float = setting(100.0, min=0, cli=False, help="N s/m, shape contact damping")
    contact_gap: float = setting(0.0, min=0, cli=False, help="m, contacts are detected this far before touching")
    solver: Solver = setting(Solver.NEWTON, choices=Solver, cli=False, help="MuJoCo constraint solver (newton: exact "
                             "Hessian per iteration; cg: conjugate gradient, cheaper iterations)")
    solver_iterations: int = setting(20, min=1, cli=False, help="MuJoCo solver iterations")
    ls_iterations: int = setting(10, min=1, cli=False, help="MuJoCo line-search iterations")
    tolerance: float = setting(1e-8, min=0, cli=False, help="MuJoCo solver tolerance (relative cost improvement below "
                               "which a world's solve stops before solver_iterations; MuJoCo's default 1e-8)")
    cone: Cone = setting(Cone.ELLIPTIC, choices=Cone, cli=False, help="friction cone")
    impratio: float = setting(20.0, min=0, min_exclusive=True, cli=False,
                              help="MuJoCo frictional-to-normal impedance ratio (1 lets held objects slip)")
    integrator: Integrator = setting(Integrator.IMPLICITFAST, choices=Integrator, cli=False, help="MuJoCo integrator")
    # The capacities size buffers that every substep's kernels run over; what a world actually holds is far
    # less (benchmarks/NOTES_verify.md, "Capacities"). A world that overflows one is never judged a success.
    contacts_per_world: int = setting(128, min=1, cli=False, help="MuJoCo Warp's contact slots per world (nconmax; one "
                                      "buffer shared by the batch's worlds)")
    constraints_per_world: int | None = setting(None, min=1, cli=False, help="MuJoCo Warp's constraint rows per world "
                                                "(njmax; none: 4 x contacts_per_world)")
    pipeline_contacts_per_world: int | None = setting(None, min=1, cli=False, help="Newton collision pipeline's contact "
                                                      "slots per world (one buffer shared by the batch's worlds; none: "
                                                      "Newton's own estimate)")
    multiccd: bool = setting(False, cli=False, help="MuJoCo's own contacts (mujoco_cpu, mujoco_warp): several contacts per "
                             "convex pair (MuJoCo's multiccd) instead of one")
    region_samples: int = setting(1024, min=1, cli=False, help="surface samples per region for the proximity checks")
    seed: int = setting(0, min=0, help="random seed of the region samples")
    batch: int | None = setting(None, min=1, help="grasps per batch, spanning objects (none: 4096 on a GPU, 128 on the CPU)")
    worlds: int | None = setting(None, min=1, help="sequence mode: worlds of a batch's model (none: one per grasp); fewer run "
                                 "the batch's grasps in turn, a world taking its object's next grasp as the last leaves it "
                                 "(with close_steps equal to push_steps; otherwise once every world is free; at least one "
                                 "world per object)")
    second_opinion: bool = setting(False, cli=False, help="re-simulate every grasp the batch accepts in MuJoCo C (its own "
                                   "contacts, one grasp at a time): a grasp succeeds only if both simulators hold it")
    second_opinion_substeps: int = setting(8, min=1, cli=False, help="MuJoCo C substeps per step of the second opinion "
                                           "(8: 1.25 ms, the cross-check's default)")

    def __post_init__(self):
        validate(self)
        if not self.directions:
            raise CordexError("verify.directions", "needs at least one direction")
        if self.max_penetration is not None and self.max_penetration < 0:
            self.max_penetration = None
        if self.second_opinion and self.backend == Backend.MUJOCO_CPU:
            raise CordexError("verify.second_opinion", "asks MuJoCo C again: it has nothing to add to backend mujoco_cpu")
        if self.worlds is not None and self.mode == VerifyMode.PARALLEL:
            raise CordexError("verify.worlds", "runs a batch's grasps in turn, which only sequence mode does (parallel mode "
                                               "gives each grasp a world per direction)")
        if self.closing == Closing.TOWARD_OBJECT and self.open_clearance is not None:
            raise CordexError("verify.open_clearance", "opens the closing chains only; it does not combine with "
                                                       "closing=toward_object, which opens every joint")

    def to_dict(self) -> dict:
        return to_dict(self)


def _protocol(cfg) -> dict:
    """The protocol fields of a ``VerifyConfig`` or of its JSON form (a results file's ``meta["protocol"]``);
    fields a dict lacks take the defaults."""
    d = cfg.to_dict() if isinstance(cfg, VerifyConfig) else dict(cfg or {})
    base = {f.name: f.default for f in dataclasses.fields(VerifyConfig) if f.default is not dataclasses.MISSING}
    out = {k: d.get(k, base[k]) for k in ("mode", "directions", "dt", "push_steps", "force_scale", "max_displacement")}
    out["mode"] = str(getattr(out["mode"], "value", out["mode"]))
    return out


def closing_sense(hand, root_pos, root_quat, q, centre, eps: float = 1e-4) -> np.ndarray:
    """(N, dof) +1 where raising a joint at the grasp brings the primitives it moves towards ``centre``
    (N, 3) (their mean distance to it falls), -1 where it takes them away (+1 for a joint that moves no
    primitive); in the grasp's frame (the object's). D(R,O)'s controller picks each joint's closing sense
    this way, from its link's direction."""
    from .adapt import _geom_moved_by

    q = hand.check_q(q)
    moved = _geom_moved_by(hand).astype(bool)  # (geom, dof)
    links = np.array([g.link for g in hand.geoms], np.int64)
    local = np.array([g.pose.p for g in hand.geoms], np.float64)
    centre = np.asarray(centre, np.float64).reshape(-1, 3)

    def distance(qq):
        R, P = hand.fk_numpy(root_pos, root_quat, qq)
        x = np.einsum("ngij,gj->ngi", R[:, links], local) + P[:, links]
        return np.linalg.norm(x - centre[:, None], axis=-1)  # (N, geom)

    d0, sense = distance(q), np.ones(q.shape)
    for a in np.nonzero(moved.any(axis=0))[0]:
        qq = q.copy()
        qq[:, a] += eps
        sense[:, a] = np.where((distance(qq) - d0)[:, moved[:, a]].mean(axis=1) <= 0, 1.0, -1.0)
    return sense


def closing_ends(hand, cfg, root_pos, root_quat, q, centre) -> tuple[np.ndarray, np.ndarray]:
    """(N, dof) each, where the joints open towards and how far they close under ``cfg.closing``: the start
    is ``q + opening x (open_end - q)``, the drive target ``q + squeeze_fraction x close_step``, both clipped
    to the limits. ``open_pose``: the closing joints from the hand's open pose (``close_step = q - open``),
    the others stay; ``toward_object``: every joint between its limits, its sense from :func:`closing_sense`
    (``centre`` (N, 3), the object's centre of mass in the grasp's frame; ``close_step`` runs to the
    closing limit)."""
    q = hand.check_q(q)
    if Closing(cfg.closing) == Closing.OPEN_POSE:
        closing = hand.squeeze_joints.astype(np.float64)
        q_open = hand.open_pose[None] * closing + q * (1.0 - closing)
        return q_open, q - q_open
    closes_up = closing_sense(hand, root_pos, root_quat, q, centre) > 0
    lo, hi = np.broadcast_to(hand.lower, q.shape), np.broadcast_to(hand.upper, q.shape)
    return np.where(closes_up, lo, hi), np.where(closes_up, hi, lo) - q


def push_reach(cfg) -> np.ndarray:
    """Metres, per direction (``directions`` order): the farthest the protocol's pushes alone can
    move a free object from rest, measured as ``displacement`` is (from its pose after closing).

    A push accelerates the object by at most a = ``force_scale`` (N/kg = m/s^2) for
    T = ``push_steps`` x ``dt`` s; the closing applies no external force and gravity is off.
    ``parallel``: every direction starts from the closed grasp, a T^2 / 2 each. ``sequence``: the
    pushes follow each other and the velocity one leaves carries into the next; whatever their
    directions, after k pushes (duration kT) the object is at most a (k T)^2 / 2 away (|x(t)| <=
    a t^2 / 2 under any acceleration of magnitude <= a from rest; the same as summing, push by push,
    the reach v T + a T^2 / 2 from the speed v <= (k - 1) a T the earlier pushes left). Defaults
    (a 0.5 m/s^2, T 1 s): 0.25 m per push in parallel; 0.25, 1, 2.25, 4, 6.25, 9 m in sequence.
    The solver's time steps overshoot this by a factor 1 + 1 / (steps x substeps) (semi-implicit
    Euler), and an object may leave the closing with some speed: ``EJECTION_SAFETY`` covers both.
    ``cfg`` is a ``VerifyConfig`` or its JSON form."""
    p = _protocol(cfg)
    t = p["push_steps"] * p["dt"]
    k = np.arange(1, len(p["directions"]) + 1, dtype=np.float64)
    if p["mode"] == VerifyMode.PARALLEL.value:
        k = np.ones_like(k)
    return 0.5 * p["force_scale"] * (k * t) ** 2


def ejection_bound(cfg) -> np.ndarray:
    """Metres, per direction: ``EJECTION_SAFETY`` x :func:`push_reach`, and at least ``max_displacement``
    (so an ejected grasp is always an unstable one). Defaults: 0.5, 2, 4.5, 8, 12.5, 18 m in sequence."""
    return np.maximum(EJECTION_SAFETY * push_reach(cfg), _protocol(cfg)["max_displacement"])


def ejections(displacement, cfg, pushed=None) -> np.ndarray:
    """(N, D) bool: the directions pushed (``pushed`` (N, D), default all) in which an object ended farther than
    :func:`ejection_bound` (or at a non-finite displacement: the simulation diverged). A grasp is ejected if any is true."""
    out = ~(np.asarray(displacement, np.float64) <= ejection_bound(cfg))
    return out if pushed is None else out & np.asarray(pushed, bool)


def describe_ejections(count: int, bound) -> str:
    """The summary line of ``count`` ejected grasps under the bound (m per direction) that flagged them."""
    b = [float(x) for x in bound]
    where = f"{b[0]:.2f} m" if max(b) - min(b) < 5e-3 else f"{b[0]:.2f} m after the first push, up to {b[-1]:.2f} m after the last"
    return (f"{count} grasp{'s' if count != 1 else ''} ejected the object (moved > {where}, farther than the pushes can "
            f"move a free object: a contact blow-up, not a slip)")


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
    object_dof: int  # first velocity coordinate of the object's free joint
    dofs_per_world: int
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
        p = surface_samples(asset.vertices, asset.faces, n, seed + k, oversample=4, face_mask=mask)[0]
        pos.append(p)
        sets.append(np.full(len(p), k, np.int32))
    return np.concatenate(pos), np.concatenate(sets)


# a padding world (a batch shorter than the model) holds the hand this far from its object: no contact, no cost
PAD_DISTANCE = 10.0
OVERFLOW_PREFIX = "overflow:"  # the failure of a grasp whose simulation overflowed a capacity

# The solver's overflow bits that mean a world's contacts or constraint rows did not fit (mujoco_warp's
# OverflowType and Newton's OverflowBits); its ITERATIONS / LS_ITERATIONS bits (an unconverged solve) do not count
# (CCD: a convex pair past MuJoCo's CCD slots is skipped, its contacts never written)
_CAPACITY_BITS = ("NEFC", "NJMAX_NNZ", "BROADPHASE", "NARROWPHASE", "CCD", "HFIELD", "NVMAX", "CONTACT_PIPELINE",
                  "SOLVER_NCONMAX")


def _overflow_flags() -> dict[str, int]:
    import mujoco_warp as mjw
    import newton

    flags = {f.name: int(f) for f in mjw.OverflowType}
    flags.update({f.name: int(f) for f in newton.solvers.SolverMuJoCo.OverflowBits})
    return {k: flags[k] for k in _CAPACITY_BITS if k in flags}


def capacity_overflow_bits() -> int:
    """The per-world overflow bits a verification run counts as a capacity overflow."""
    bits = 0
    for v in _overflow_flags().values():
        bits |= v
    return bits


def overflow_names(bits: int) -> str:
    """``bits`` (:func:`capacity_overflow_bits`) as lower-case buffer names joined by '+' (``nefc+contact_pipeline``)."""
    return "+".join(k.lower() for k, v in _overflow_flags().items() if bits & v) or f"bits_{bits}"


def match_mujoco_warp_invweight0(mj_model) -> int:
    """Give a MuJoCo C model the body weights MuJoCo Warp derives from the same model (in place); returns how
    many bodies changed.

    A contact's regularization (its ``efc_R``, hence how soft it is) comes from ``body_invweight0`` of the two
    bodies. A hand link whose centre of mass lies on its joint axes at ``qpos0`` (the hand files put each link's
    centre of mass at its joint origin: the Shadow's knuckles, proximal phalanges and thumb base, the Inspire's
    proximal phalanges) has no translational weight there: MuJoCo C leaves it 0, so such a link's contacts are
    regularized by the other body alone (against the fixed palm: ``mjMINVAL``, a hard constraint), while MuJoCo
    Warp (``set_const``'s ``_finalize_body_invweight0``: "prevent degenerate constraints") takes the rotational
    weight in its place, and the other way round. This applies MuJoCo Warp's rule, so that the MuJoCo C
    reference simulates the batch's contacts (``benchmarks/NOTES_verify.md``)."""
    import mujoco

    w = mj_model.body_invweight0
    t, r = w[:, 0].copy(), w[:, 1].copy()
    no_t, no_r = t < mujoco.mjMINVAL, r < mujoco.mjMINVAL
    w[no_t & ~no_r, 0] = r[no_t & ~no_r]
    w[no_r & ~no_t, 1] = t[no_r & ~no_t]
    w[0] = 0.0
    return int(np.sum(no_t ^ no_r))


class MixedVerifier:
    """A batched Newton verification model for one hand and a fixed number of grasps, each world
    holding its grasp's object.

    ``objects``: ``(object_usd, asset)`` pairs; ``grasp_object[i]``: the object (an index into
    ``objects``) of grasp ``i`` of every batch. The world of a grasp holds the hand and that object,
    with its collision pieces, mass and inertia (so the push, ``force_scale`` x its mass, is its
    own), and the region and surface samples and mesh of that object answer its functional,
    avoidance and penetration checks. Worlds never interact: a grasp's results are the same whatever
    the other worlds hold, bit for bit on the CPU (``tests/test_verify.py`` checks this against
    single-object batches), with one exception: the contact buffers are shared by the batch's worlds, so
    when one of them overflows (which world lost contacts cannot be told) every world's grasp fails
    (``overflow``). Consecutive worlds of one object are one replication of a model of the
    hand and that object (a batch of one object is one replication, and verifies as before, bit for bit).

    Build once, call :meth:`run` for every batch: up to ``num_grasps`` grasps fill the first worlds (the
    others hold the hand ``PAD_DISTANCE`` from their object); in sequence mode a batch may hold more, which
    the worlds run in turn (:meth:`run`).
    """

    def __init__(self, hand, hand_usd: str, objects, grasp_object, cfg: VerifyConfig | None = None, device=None):
        import newton

        self.cfg = cfg = cfg or VerifyConfig()
        self.hand, self.hand_usd = hand, str(hand_usd)
        self.device = wp.get_device(device)
        self.objects = [(str(p), a) for p, a in objects]
        self.grasp_object = np.asarray(grasp_object, np.int64).reshape(-1)
        self._reference_models = {}  # the second opinion's MuJoCo C models by object file, built on first use
        self.num_grasps = len(self.grasp_object)
        self.num_dirs = len(cfg.directions)
        self.rep = self.num_dirs if cfg.mode == "parallel" else 1
        self.worlds = self.num_grasps * self.rep
        if self.num_grasps < 1:
            raise CordexError("verify", "need at least one grasp per batch")
        if not self.objects:
            raise CordexError("verify", "need at least one object")
        if self.grasp_object.min() < 0 or self.grasp_object.max() >= len(self.objects):
            raise CordexError("verify", f"grasp objects must index the {len(self.objects)} objects")
        for p, a in self.objects:
            missing = [f for f in a.designated_fingers if f not in hand.fingers]
            if missing:  # the functional check would not test them
                raise CordexError(p, f"designated finger(s) {', '.join(missing)} not fingers of hand '{hand.name}' "
                                     f"({', '.join(hand.fingers)}): the functional check cannot be made")
            if a.mass <= 0:
                raise CordexError(p, "object has no mass")
        cpu = cfg.backend == "mujoco_cpu"
        if cpu and self.worlds != 1:
            raise CordexError("verify", "the mujoco_cpu backend simulates one world: use one world (batches of one grasp, "
                                        "or verify.worlds 1 for the grasps of one object)")
        # (world,) the object of each world: a grasp's worlds (one per direction in parallel mode) are consecutive
        self.world_object = np.repeat(self.grasp_object, self.rep)
        # (world, 3) each world's object's centre of mass in its frame (verify.closing=toward_object closes towards it)
        self.world_com = np.array([a.center_of_mass for _, a in self.objects], np.float64)[self.world_object]

        hb = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        newton.solvers.SolverMuJoCo.register_custom_attributes(hb)
        try:
            hb.add_usd(hand_usd, floating=False)
        except Exception as e:
            raise CordexError(hand_usd, f"Newton could not load the hand ({str(e).splitlines()[0][:200]})") from None
        templates, tables = {}, {}
        for o in dict.fromkeys(self.world_object.tolist()):  # the objects the worlds hold, in order of first use
            templates[o], tables[o] = self._template(newton, hb, o)
        first = tables[self.world_object[0]]
        for o, t in tables.items():
            if (t.bodies_per_world, t.coords_per_world, t.object_body, t.object_coord, t.object_dof, t.dofs_per_world) != \
                    (first.bodies_per_world, first.coords_per_world, first.object_body, first.object_coord, first.object_dof,
                     first.dofs_per_world) \
                    or not np.array_equal(t.link_body, first.link_body) or not np.array_equal(t.joint_coord, first.joint_coord):
                raise CordexError(self.objects[o][0], "this object's model is laid out unlike the others' (expected one free rigid body)")
        self.tables = first
        self._template_q = np.stack([tables[o].template_q for o in self.world_object])  # (world, coords)
        b = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        w = 0
        while w < self.worlds:  # one replication per run of consecutive worlds of the same object
            e = w + 1
            while e < self.worlds and self.world_object[e] == self.world_object[w]:
                e += 1
            b.replicate(templates[self.world_object[w]], e - w)
            w = e
        self.model = m = b.finalize(device=self.device)
        own = cfg.backend in (Backend.MUJOCO_CPU, Backend.MUJOCO_WARP)  # MuJoCo's own contacts, found again every substep
        if cfg.backend == Backend.MUJOCO_WARP and len(set(self.world_object.tolist())) > 1:
            raise CordexError("verify.backend mujoco_warp", "takes the grasps of one object per batch (MuJoCo's own contacts "
                                                            "are not checked for batches mixing objects); the verify job "
                                                            "batches it so")
        self.solver = newton.solvers.SolverMuJoCo(
            m, use_mujoco_contacts=own, use_mujoco_cpu=cpu, solver=cfg.solver.value, integrator=cfg.integrator.value, cone=cfg.cone.value,
            iterations=cfg.solver_iterations, ls_iterations=cfg.ls_iterations, tolerance=cfg.tolerance, impratio=cfg.impratio,
            nconmax=cfg.contacts_per_world,
            njmax=cfg.constraints_per_world or 4 * cfg.contacts_per_world, **({"enable_multiccd": True} if cfg.multiccd else {}))
        if cpu:  # MuJoCo C: the contacts' regularization from the constants MuJoCo Warp uses
            match_mujoco_warp_invweight0(self.solver.mj_model)
        opt = getattr(getattr(self.solver, "mjw_model", None), "opt", None)
        if opt is not None and hasattr(opt, "warn_overflow"):  # an unconverged line search is not an error here
            try:
                import mujoco_warp as mjw

                opt.warn_overflow &= ~int(mjw.OverflowType.LS_ITERATIONS)
            except (ImportError, AttributeError, TypeError):
                pass
        self.pipeline = None if own else newton.CollisionPipeline(
            m, deterministic=True, **({"rigid_contact_max": self.worlds * cfg.pipeline_contacts_per_world}
                                      if cfg.pipeline_contacts_per_world else {}))
        self.contacts = None if own else self.pipeline.contacts()
        # (world,) the capacity overflows seen during a batch (capacity_overflow_bits(); MuJoCo Warp only)
        self._observables = None if cpu else self.solver.observables({newton.solvers.SolverMuJoCo.ObservableKind.OVERFLOW})
        self._overflow = wp.zeros(self.worlds, dtype=wp.int32, device=self.device)
        self._capacity_bits = capacity_overflow_bits()
        # a full collision-pipeline buffer counts as an overflow (some writers stop counting at the capacity)
        self._pipeline_full = (wp.zeros(1, dtype=wp.int32, device=self.device), 1, 0) if self.contacts is None else (
            self.contacts.rigid_contact_count, int(self.contacts.rigid_contact_max), _overflow_flags()["CONTACT_PIPELINE"])
        self.states = [m.state(), m.state()]
        self.scratch = m.state()
        self.control = m.control()
        self.force = wp.zeros(self.worlds, dtype=wp.vec3, device=self.device)
        # (world,) kg: each world's object mass as the model holds it (the push is force_scale x this)
        self.world_mass = m.body_mass.numpy().reshape(self.worlds, self.tables.bodies_per_world)[:, self.tables.object_body].astype(np.float64)
        self._geoms = self._geom_tables()
        dev = self.device
        pos, sets, start, self.object_has_set = [], [], [0], []
        for _, a in self.objects:
            p, s = _region_samples(a, cfg.region_samples, cfg.seed)
            pos.append(p)
            sets.append(s)
            start.append(start[-1] + len(p))
            self.object_has_set.append([bool((s == k).any()) for k in range(3)])
        self._samples = {"pos": wp.array(np.concatenate(pos).astype(np.float32), dtype=wp.vec3, device=dev),
                         "set": wp.array(np.concatenate(sets), dtype=wp.int32, device=dev),
                         "start": wp.array(np.array(start, np.int32), dtype=wp.int32, device=dev),
                         "max_count": int(np.diff(start).max())}
        self._meshes = [object_mesh(a, dev) for _, a in self.objects]
        self._mesh_ids = wp.array(np.array([mesh.id for mesh in self._meshes], np.uint64), dtype=wp.uint64, device=dev)
        self._world_object = wp.array(self.world_object.astype(np.int32), dtype=wp.int32, device=dev)
        self._graph = None

    # ---------------------------------------------------------------- set-up
    def _template(self, newton, hand_builder, o: int):
        """The model of one world holding object ``o``: the hand, then the object as a free body, with
        the protocol's drives and contact materials; and its index tables."""
        cfg = self.cfg
        object_usd = self.objects[o][0]
        tb = newton.ModelBuilder(gravity=(0.0, 0.0, 0.0))
        newton.solvers.SolverMuJoCo.register_custom_attributes(tb)
        tb.add_builder(hand_builder)
        nh_bodies, nh_joints = tb.body_count, tb.joint_count
        try:
            tb.add_usd(object_usd)
        except Exception as e:
            raise CordexError(object_usd, f"Newton could not load the object ({str(e).splitlines()[0][:200]})") from None
        if tb.body_count != nh_bodies + 1 or tb.joint_type[-1] != newton.JointType.FREE:
            raise CordexError(object_usd, "expected one free rigid body")
        tables = self._tables(tb, nh_bodies, nh_joints)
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
        return tb, tables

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
                       object_dof=int(tb.joint_qd_start[nh_joints]), dofs_per_world=len(tb.joint_qd),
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

    def _opening_groups(self) -> tuple[np.ndarray, np.ndarray, dict]:
        """The hand's closing chains: closing actuators that move a common primitive are one chain (a
        finger). Returns (dof,) chain of each actuator (-1: not closing), (geom,) chain of each
        primitive (-1: moved by no closing actuator, e.g. the palm), and the device geom table
        grouped by chain for :func:`~cordex_warp.kernels.verify_worlds.world_group_depth`."""
        from .adapt import _geom_moved_by

        h = self.hand
        moved = _geom_moved_by(h) * h.squeeze_joints[None]  # (geom, actuator)
        chain = -np.ones(h.dof, np.int64)
        closing = np.nonzero(h.squeeze_joints)[0].tolist()
        parent = {a: a for a in closing}

        def root(a):
            while parent[a] != a:
                a = parent[a]
            return a

        for g in range(len(h.geoms)):
            acts = np.nonzero(moved[g])[0].tolist()
            for a in acts[1:]:
                parent[root(a)] = root(acts[0])
        roots = sorted({root(a) for a in closing})
        for a in closing:
            chain[a] = roots.index(root(a))
        geom_chain = np.array([chain[np.nonzero(moved[g])[0][0]] if moved[g].any() else -1 for g in range(len(h.geoms))], np.int32)
        geoms = dict(self._geoms, group=wp.array(geom_chain, dtype=wp.int32, device=self.device), num_groups=len(roots))
        return chain, geom_chain, geoms

    def _group_depth(self, rp, rq, q_full, geoms) -> np.ndarray:
        """(world, chain) interpenetration, both ways, of each closing chain's primitives with the object."""
        import newton

        from .kernels.verify_worlds import world_group_depth

        Q = self._world_q(rp, rq, q_full)
        self.scratch.joint_q.assign(Q.reshape(-1).astype(np.float32))
        newton.eval_fk(self.model, self.scratch.joint_q, self.scratch.joint_qd, self.scratch)
        return world_group_depth(self._mesh_ids, geoms, self._samples, self._world_object, self.tables.bodies_per_world,
                                 self.tables.object_body, self.scratch.body_q, SET_SURFACE)

    def _start_opening(self, rp, rq, qa, q_open) -> np.ndarray:
        """(world, dof) how far each joint opens from the grasp ``qa`` towards ``q_open`` at the start:
        ``open_fraction`` everywhere (D(R,O)), or with ``open_clearance`` per closing chain the largest of
        ``open_fraction x k / open_steps`` (k = 0 .. open_steps) at which, and at every smaller one, the
        chain's primitives are no deeper in the object than at the grasp plus ``open_clearance``. The chains
        are opened together at each trial fraction; they move disjoint primitives, so each chain's depth
        does not depend on the others' opening."""
        cfg, h = self.cfg, self.hand
        W = len(qa)
        if cfg.open_clearance is None or cfg.open_fraction <= 0:
            return np.full((W, h.dof), cfg.open_fraction)
        if not hasattr(self, "_chains"):
            self._chains = self._opening_groups()
        chain, _, geoms = self._chains
        G = geoms["num_groups"]
        if G == 0:
            return np.full((W, h.dof), cfg.open_fraction)
        fr = cfg.open_fraction * np.arange(cfg.open_steps + 1) / cfg.open_steps
        allowed = self._group_depth(rp, rq, h.full_q(qa), geoms) + cfg.open_clearance
        best = np.zeros((W, G), np.int64)  # the largest step so far with every step up to it clear
        clear = np.ones((W, G), bool)
        for k in range(1, len(fr)):
            d = self._group_depth(rp, rq, h.full_q(np.clip(qa + fr[k] * (q_open - qa), h.lower, h.upper)), geoms)
            clear &= d <= allowed
            best = np.where(clear, k, best)
        out = np.zeros((W, h.dof))
        for a in range(h.dof):
            if chain[a] >= 0:
                out[:, a] = fr[best[:, chain[a]]]
        return out

    # ---------------------------------------------------------------- stepping
    def _step(self):
        from .kernels.proximity import push_forces
        from .kernels.verify_worlds import accumulate_overflow

        s = self.states
        if self.pipeline is not None:
            self.pipeline.collide(s[0], self.contacts)
        n = self.cfg.substeps
        for i in range(n):
            src, dst = s[i % 2], s[(i + 1) % 2]
            push_forces(self.tables.bodies_per_world, self.tables.object_body, self.force, src.body_f)
            self.solver.step(src, dst, self.control, self.contacts, self.cfg.dt / n, observables=self._observables)
            if self._observables is not None:
                accumulate_overflow(self._capacity_bits, self._observables.overflow, self._overflow, *self._pipeline_full)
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

        t = self.tables
        Q = self._template_q.copy()
        Q[:, t.joint_coord] = q_full
        iq = quat_conj(np.asarray(root_quat, np.float64))
        Q[:, t.object_coord:t.object_coord + 3] = -quat_rotate(iq, np.asarray(root_pos, np.float64))
        Q[:, t.object_coord + 3:t.object_coord + 7] = wxyz_to_xyzw(iq)
        return Q

    def _proximity(self, state) -> np.ndarray:
        from .kernels.verify_worlds import world_region_proximity

        return world_region_proximity(self._geoms, self._samples, self._world_object, self.tables.bodies_per_world,
                                      self.tables.object_body, state.body_q, 3).numpy()

    def _hand_in_object(self, state) -> np.ndarray:
        from .kernels.verify_worlds import world_hand_in_object_depth

        return world_hand_in_object_depth(self._mesh_ids, self._world_object, self._geoms, self.tables.bodies_per_world,
                                          self.tables.object_body, state.body_q).numpy()

    def _object_pose(self, state) -> np.ndarray:
        bq = state.body_q.numpy().reshape(self.worlds, self.tables.bodies_per_world, 7)
        return bq[:, self.tables.object_body].astype(np.float64)

    def run(self, root_pos, root_quat, q, record: list[int] | None = None, grasp_object=None) -> dict:
        """Verify grasps (object-frame root poses, wxyz; actuated joint angles), grasp ``i`` on object
        ``grasp_object[i]`` (default: the worlds' own objects, ``self.grasp_object[:N]``, a world each; with more
        grasps than worlds, the model's one object).

        Sequence mode: the worlds are slots, each running grasps of its object one after another, so a batch
        may hold more grasps than worlds. A grasp leaves its world when its last push is done or, with
        ``early_exit``, when it fails one; the next grasp of that object takes the world at once where
        ``close_steps`` equals ``push_steps`` (every world then runs blocks of that many steps, each at its
        own phase), else once every world is free. A world's grasp sees only its own world: its results do
        not depend on the batch it ran in. Parallel mode: at most ``num_grasps`` grasps, one world per grasp
        and direction.

        Returns per-grasp arrays (see the module docstring) and, for grasps listed in ``record``
        (indices into this batch), their recordings under ``"recordings"``.
        """
        from .transforms import quat_conj, quat_rotate

        cfg, h, t = self.cfg, self.hand, self.tables
        n = len(q)
        if grasp_object is not None:
            go = np.asarray(grasp_object, np.int64).reshape(-1)
        elif n <= self.num_grasps or len(self.objects) == 1:
            go = self.grasp_object[:n] if n <= self.num_grasps else np.zeros(n, np.int64)
        else:
            raise CordexError("verify", f"{n} grasps for {self.num_grasps} worlds of {len(self.objects)} objects: name each "
                                        "grasp's object (grasp_object)")
        if n < 1 or len(go) != n or len(root_pos) != n or len(root_quat) != n:
            raise CordexError("verify", f"a batch needs one object, root pose and joint vector per grasp (got {len(go)}, "
                                        f"{len(root_pos)}, {len(root_quat)} for {n} grasps)")
        parallel = cfg.mode == "parallel"
        if parallel and (n > self.num_grasps or not np.array_equal(go, self.grasp_object[:n])):
            raise CordexError("verify", f"parallel mode verifies up to {self.num_grasps} grasps on the worlds' own objects")
        missing = set(go.tolist()) - set(self.world_object.tolist())
        if missing:
            raise CordexError("verify", f"no world of this model holds object {sorted(missing)[0]}")
        W, D, rep = self.worlds, self.num_dirs, self.rep
        root_pos = np.asarray(root_pos, np.float64)
        root_quat = np.asarray(root_quat, np.float64)
        root_quat = root_quat / np.linalg.norm(root_quat, axis=1, keepdims=True)
        qa_all = h.check_q(np.asarray(q, np.float64))
        F = len(h.fingers)
        # per grasp: what the simulation measured
        g = {"disp": np.full((n, D), np.nan), "rot": np.full((n, D), np.nan), "pushed": np.zeros((n, D), bool),
             "pen": np.zeros(n), "grasp_finger_d": np.full((n, F), np.nan), "finger_d": np.full((n, F), np.nan),
             "avoid_d": np.full(n, np.inf), "closing_disp": np.zeros(n), "opening": np.zeros((n, h.dof)),
             "overflow": np.zeros(n, np.int32)}
        # per world: its grasp (-1: none), phase (0 closing, k > 0 pushing direction k - 1), the grasp's root pose
        # and joints (a world without a grasp holds the last grasp's hand PAD_DISTANCE from its object)
        slot, phase = np.full(W, -1), np.zeros(W, np.int64)
        self._w = {"rp": np.repeat(root_pos[-1:] + np.array([[0.0, 0.0, PAD_DISTANCE]]), W, 0),
                   "rq": np.repeat(root_quat[-1:], W, 0), "qa": np.repeat(qa_all[-1:], W, 0),
                   "start": np.zeros((W, 7)), "closed": np.zeros((W, 7))}
        queue = {o: list(np.nonzero(go == o)[0][::-1]) for o in dict.fromkeys(go.tolist())}  # popped from the end
        rec = {int(i) for i in (record or [])}
        frames = {i: [] for i in rec}
        hook_worlds = {}  # world -> recorded grasp it holds

        def on_step(_i=None):
            if hook_worlds:
                bq = self.states[0].body_q.numpy().reshape(W, t.bodies_per_world, 7)
                for w, i in hook_worlds.items():
                    frames[i].append(bq[w].copy())

        hook = on_step if rec else None
        force_dirs = np.array([DIRECTIONS[d] for d in cfg.directions], np.float64)
        # world force = R(inv(root_quat)) @ e (the object's axes at the start are the grasp frame's), force_scale x the mass
        magnitude = (cfg.force_scale * self.world_mass)[:, None]
        early = cfg.early_exit and not parallel
        refill = not parallel and cfg.close_steps == cfg.push_steps
        self._overflow.zero_()
        first, released = True, np.zeros(W, bool)
        while True:
            # worlds without a grasp take the next of their object's (all at once, or as they come free)
            free = slot < 0
            take_w, take_g = [], []
            if free.all() or (refill and free.any()):
                for w in np.nonzero(free)[0].tolist():
                    if parallel:
                        if first and w // rep < n:
                            take_w.append(w), take_g.append(w // rep)
                        continue
                    qo = queue.get(int(self.world_object[w]))
                    if qo:
                        take_w.append(w), take_g.append(int(qo.pop()))
            taken = np.zeros(W, bool)
            taken[take_w] = True
            if (released & ~taken).any():  # nothing left for them: out of reach until the batch ends
                self._park(released & ~taken)
            released[:] = False
            if take_w or first:
                self._assign(np.array(take_w, np.int64), np.array(take_g, np.int64), root_pos, root_quat, qa_all, g, first)
                slot[take_w], phase[take_w] = take_g, 0
                first = False
                if rec:
                    bq = self.states[0].body_q.numpy().reshape(W, t.bodies_per_world, 7)
                    for w, i in zip(take_w, take_g):
                        if i in rec and w % rep == 0:
                            hook_worlds[w] = i
                            frames[i].append(bq[w].copy())
            active = slot >= 0
            if not active.any():
                break
            # one block: the closing worlds close, the others push along their direction
            k_dir = np.arange(W) % D if parallel else np.clip(phase - 1, 0, D - 1)
            pushing = active & (phase > 0)
            e = np.where(pushing[:, None], force_dirs[k_dir], 0.0)
            self.force.assign((quat_rotate(quat_conj(self._w["rq"]), e) * magnitude).astype(np.float32))
            self._steps(cfg.push_steps if pushing.any() else cfg.close_steps, hook)
            done = self._harvest(slot, phase, pushing, active & ~pushing, k_dir, g, early)
            if done.any():  # (a world's flags are cleared when it starts its next grasp)
                np.bitwise_or.at(g["overflow"], slot[done], self._overflow.numpy()[done])
                hook_worlds = {w: i for w, i in hook_worlds.items() if not done[w]}
                slot[done] = -1
                released = done & (not parallel)
        self.force.zero_()
        out = self._judge(go, g["disp"], g["rot"], g["pen"], g["finger_d"], g["avoid_d"], g["pushed"])
        out.update(self._overflowed(out, g["overflow"]))
        if cfg.second_opinion and cfg.backend != Backend.MUJOCO_CPU:
            out.update(self._second_opinion(out, go, root_pos, root_quat, qa_all))
        # not saved in results files: where a grasp was lost (benchmarks/eval_grasps.py reports them)
        out["start_opening"] = g["opening"]  # (n, dof): the fraction each joint started opened

        # (n, F) m and (n,): the functional check at the grasp as given, each object's grasps by its own region
        def at_grasp(o, sel):
            d, _, fn = region_check(cfg, h.fingers, self.objects[o][1].designated_fingers, self.object_has_set[o][SET_FUNCTIONAL],
                                    g["grasp_finger_d"][sel])
            return {"grasp_finger_distance": d, "functional_at_grasp": fn}
        out.update(self._by_object(go, at_grasp))
        out["closing_displacement"] = g["closing_disp"]  # (n,) m: how far the object moved while the hand closed
        if rec:
            out["recordings"] = {i: self._recording(np.array(frames[i]), root_pos[i], root_quat[i]) for i in sorted(rec) if frames[i]}
        return out

    def _assign(self, worlds, grasps, root_pos, root_quat, qa_all, g, first: bool):
        """Start grasps ``grasps`` in ``worlds`` (each (k,)): the hand opened (``open_fraction``) at the grasp's root
        pose, the object at rest, the drive targets past the grasp, the solver's warm start cleared; and each
        grasp's initial penetration and fingers' distances to the functional region at the grasp as given. The
        other worlds are left bit for bit (``first``: every world is set, those without a grasp to their
        padding)."""
        import newton

        cfg, h, t, W, m = self.cfg, self.hand, self.tables, self.worlds, self.model
        w = self._w
        w["rp"][worlds], w["rq"][worlds], w["qa"][worlds] = root_pos[grasps], root_quat[grasps], qa_all[grasps]
        rp, rq, qa = w["rp"], w["rq"], w["qa"]
        q_open, close_step = closing_ends(h, cfg, rp, rq, qa, self.world_com)
        opening = self._start_opening(rp, rq, qa, q_open)  # (W, dof) per joint: how far it opens
        q_start = h.full_q(np.clip(qa + opening * (q_open - qa), h.lower, h.upper))
        q_target = h.full_q(np.clip(qa + cfg.squeeze_fraction * close_step, h.lower, h.upper))
        # initial penetration at the grasp as given, both ways (the hand-in-object depth is >= 0)
        sc = self.scratch
        sc.joint_q.assign(self._world_q(rp, rq, h.full_q(qa)).reshape(-1).astype(np.float32))
        newton.eval_fk(m, sc.joint_q, sc.joint_qd, sc)
        prox0 = self._proximity(sc)
        pen = np.maximum(-prox0[:, SET_SURFACE, -1], self._hand_in_object(sc))
        lead = worlds % self.rep == 0  # parallel: a grasp's checks from its first world
        wl, gl = worlds[lead], grasps[lead]
        g["pen"][gl] = pen[wl]
        g["grasp_finger_d"][gl] = prox0[wl, SET_FUNCTIONAL, :-1]  # before any step: where the grasp put the fingers
        g["opening"][gl] = opening[wl]
        # the opened start: joint coordinates and, by forward kinematics, the bodies
        sc.joint_q.assign(self._world_q(rp, rq, q_start).reshape(-1).astype(np.float32))
        sc.joint_qd.zero_()
        newton.eval_fk(m, sc.joint_q, sc.joint_qd, sc)
        T = self._template_q.copy()
        T[:, t.joint_coord] = q_target
        T = T.astype(np.float32)
        warm = getattr(getattr(self.solver, "mjw_data", None), "qacc_warmstart", None)
        mj_data = getattr(self.solver, "mj_data", None)  # MuJoCo C (mujoco_cpu): one world, its own warm start
        if mj_data is not None and len(worlds):
            mj_data.qacc_warmstart[:] = 0.0
        if first:
            for st in self.states:
                st.joint_q.assign(sc.joint_q)
                st.joint_qd.zero_()
                st.body_q.assign(sc.body_q)
                st.body_qd.zero_()
            self.control.joint_target_q.assign(T.reshape(-1))
            if warm is not None:
                warm.zero_()
        elif len(worlds):
            s0 = self.states[0]
            # the overflows the world saw while it waited (shared buffers flag every world) are not this grasp's
            for arr, src in ((s0.joint_q, sc.joint_q), (s0.body_q, sc.body_q), (s0.joint_qd, None), (s0.body_qd, None),
                             (self.control.joint_target_q, T), (warm, None), (self._overflow, None)):
                if arr is None:
                    continue
                host = arr.numpy()
                rows = host.reshape(W, -1)  # a view: the worlds' rows
                rows[worlds] = 0.0 if src is None else (src if isinstance(src, np.ndarray) else src.numpy()).reshape(W, -1)[worlds]
                arr.assign(host)
        w["start"][worlds] = self._object_pose(self.states[0])[worlds]

    def _harvest(self, slot, phase, pushing, closing, k_dir, g, early: bool) -> np.ndarray:
        """After a block: the closing worlds' grasps closed (their object's pose, the fingers' distances to the
        functional region, the avoidance distance), the pushing worlds' grasps measured (displacement and
        rotation from the closed pose); returns (W,) the worlds whose grasp is done (every push made, or with
        ``early`` one failed). Moves the worlds' phases on."""
        from .transforms import quat_conj, quat_mul, xyzw_to_wxyz

        cfg, W, D, w = self.cfg, self.worlds, self.num_dirs, self._w
        pose, prox = self._object_pose(self.states[0]), self._proximity(self.states[0])
        done = np.zeros(W, bool)
        if closing.any():
            i = slot[closing]
            w["closed"][closing] = pose[closing]
            c1 = closing & (np.arange(W) % self.rep == 0)  # parallel: a grasp's closing checks from its first world
            i1 = slot[c1]
            g["closing_disp"][i1] = np.linalg.norm(pose[c1, :3] - w["start"][c1, :3], axis=1)
            g["finger_d"][i1] = prox[c1, SET_FUNCTIONAL, :-1]
            np.minimum.at(g["avoid_d"], i, prox[closing, SET_AVOID, -1])
            phase[closing] = 1
        if pushing.any():
            i, k = slot[pushing], k_dir[pushing]
            dpos = np.linalg.norm(pose[pushing, :3] - w["closed"][pushing, :3], axis=1)
            dq = quat_mul(xyzw_to_wxyz(pose[pushing, 3:7]), quat_conj(xyzw_to_wxyz(w["closed"][pushing, 3:7])))
            ang = np.degrees(2 * np.arccos(np.clip(np.abs(dq[:, 0]), 0.0, 1.0)))
            g["disp"][i, k], g["rot"][i, k], g["pushed"][i, k] = dpos, ang, True
            np.minimum.at(g["avoid_d"], i, prox[pushing, SET_AVOID, -1])
            last = np.ones(len(i), bool) if self.rep > 1 else (k == D - 1)
            if early:
                last |= _bad_directions(cfg, dpos[:, None], ang[:, None])[0][:, 0]
            done[np.nonzero(pushing)[0][last]] = True
            phase[pushing] += 1
        return done

    def _park(self, worlds: np.ndarray):
        """Take the objects of ``worlds`` (W,) bool out of their hands' reach, at rest (verify.early_exit): each
        is moved ``PAD_DISTANCE`` up, where no contact is found, and is pushed no more (the caller zeroes its
        force); the other worlds' state is left bit for bit."""
        t, W, s0 = self.tables, self.worlds, self.states[0]
        q = s0.joint_q.numpy().reshape(W, t.coords_per_world)
        qd = s0.joint_qd.numpy().reshape(W, t.dofs_per_world)
        bq = s0.body_q.numpy().reshape(W, t.bodies_per_world, 7)
        bqd = s0.body_qd.numpy().reshape(W, t.bodies_per_world, 6)
        oc, od, ob = t.object_coord, t.object_dof, t.object_body
        q[worlds, oc + 2] += PAD_DISTANCE  # the free joint and its body move alike
        bq[worlds, ob, 2] += PAD_DISTANCE
        qd[worlds, od:od + 6] = 0.0
        bqd[worlds, ob] = 0.0
        s0.joint_q.assign(q.reshape(-1))
        s0.joint_qd.assign(qd.reshape(-1))
        s0.body_q.assign(bq.reshape(-1, 7))
        s0.body_qd.assign(bqd.reshape(-1, 6))

    @staticmethod
    def _overflowed(out, bits) -> dict:
        """The grasps of ``out`` whose simulation overflowed a capacity (contacts or constraint rows dropped):
        ``overflow`` (n,) int32 (``bits``), the :func:`capacity_overflow_bits` seen in the grasp's worlds while it
        ran; such a grasp is neither stable nor a success, its failure naming the buffers (raise
        ``verify.contacts_per_world`` and the like)."""
        bits = np.asarray(bits, np.int32)
        res = {"overflow": bits}
        if bits.any():
            bad = bits != 0
            failure = [str(f) for f in out["failure"]]
            for i in np.nonzero(bad)[0].tolist():
                failure[i] = OVERFLOW_PREFIX + overflow_names(int(bits[i]))
            res.update(stable=np.asarray(out["stable"], bool) & ~bad, success=np.asarray(out["success"], bool) & ~bad,
                       failure=failure_array(failure))
        return res

    def _second_opinion(self, out, grasp_object, root_pos, root_quat, q) -> dict:
        """The grasps of ``out`` (this batch's verdicts) that succeed, re-simulated one at a time in MuJoCo C
        (:func:`cordex_warp.crosscheck.simulate_reference`, ``second_opinion_substeps`` per step): those it does
        not hold (unstable or ejected there) fail, their failure naming it. Returns ``second_opinion`` (n,) int8
        (``OPINION_*``), ``success`` and ``failure``."""
        from .crosscheck import simulate_reference

        n = len(q)
        opinion, success = np.full(n, OPINION_NONE, np.int8), np.asarray(out["success"], bool).copy()
        failure = [str(f) for f in out["failure"]]
        asked = np.nonzero(success)[0]
        if len(asked):
            ref = simulate_reference(self.hand, self.hand_usd, self.objects, grasp_object[asked], root_pos[asked],
                                     root_quat[asked], q[asked], self.cfg, self.cfg.second_opinion_substeps, self.device,
                                     models=self._reference_models)
            held = ref["stable"] & ~ref["ejected"]
            opinion[asked] = np.where(held, OPINION_ACCEPTED, OPINION_REJECTED)
            why = stability_failures(self.cfg, *_bad_directions(self.cfg, ref["displacement"], ref["rotation"], ref.get("pushed")))
            for i, j in enumerate(asked.tolist()):
                if not held[i]:
                    success[j] = False
                    failure[j] = "second_opinion:" + why[i]
        return {"second_opinion": opinion, "success": success, "failure": failure_array(failure)}

    @staticmethod
    def _by_object(grasp_object, fn) -> dict:
        """``fn(o, sel)`` (a dict of per-grasp arrays for object ``o``'s grasps ``sel``) over every object of the
        batch, put back in batch order (strings as a Python list, each object's arrays of their own width)."""
        parts = []
        for o in dict.fromkeys(grasp_object.tolist()):
            sel = np.nonzero(grasp_object == o)[0]
            parts.append((sel, fn(o, sel)))
        out = {}
        for k, first in parts[0][1].items():
            arr = np.empty((len(grasp_object), *first.shape[1:]), object if first.dtype.kind == "U" else first.dtype)
            for sel, r in parts:
                arr[sel] = r[k]
            out[k] = arr.tolist() if first.dtype.kind == "U" else arr
        return out

    def _judge(self, grasp_object, disp, rot, pen, finger_d, avoid_d, pushed) -> dict:
        """:func:`judge` of each object's grasps (its designated fingers and regions), put back in batch order."""
        out = self._by_object(grasp_object, lambda o, sel: judge(
            self.cfg, self.hand.fingers, self.objects[o][1].designated_fingers, self.object_has_set[o], disp[sel], rot[sel], pen[sel],
            finger_d[sel], avoid_d[sel], pushed[sel]))
        out["failure"] = failure_array(out["failure"])
        return out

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


class Verifier(MixedVerifier):
    """A batched Newton verification model for one hand, one object and a fixed number of grasps
    (a :class:`MixedVerifier` whose worlds all hold ``asset``).

    Build once, call :meth:`run` for every batch (shorter batches are padded; padding never changes the
    other worlds' results; in sequence mode longer ones run in turn on the ``num_grasps`` worlds).
    """

    def __init__(self, hand, hand_usd: str, object_usd: str, asset, num_grasps: int, cfg: VerifyConfig | None = None,
                 device=None):
        if int(num_grasps) < 1:
            raise CordexError("verify", "need at least one grasp per batch")
        super().__init__(hand, hand_usd, [(object_usd, asset)], np.zeros(int(num_grasps), np.int64), cfg, device)
        self.asset = asset
        self.object_mass = float(self.world_mass[0])
        self.has_set = self.object_has_set[0]


def failure_array(failure) -> np.ndarray:
    """``failure`` strings as results files hold them: at least 96 characters wide, or as wide as the
    longest (so a grasp's row reads the same whatever it was verified or saved with)."""
    failure = [str(f) for f in failure]
    return np.array(failure, dtype=f"<U{max([96, *map(len, failure)])}")


def region_check(cfg: VerifyConfig, fingers, designated_fingers, has_functional: bool, finger_d: np.ndarray):
    """The functional check of one object's grasps from ``finger_d`` (n, F) m per hand finger (``fingers``)
    to its functional region: returns those distances (NaN where the object has no functional region or
    the proximity query found none in range), ``far`` (n, designated) whether each designated finger is
    beyond ``functional_epsilon``, and ``functional`` (n,) (every grasp, without a functional region)."""
    fingers = list(fingers)
    designated = [fingers.index(f) for f in designated_fingers if f in fingers]
    finger_d = np.where(bool(has_functional) & (finger_d <= 1e5), finger_d, np.nan)
    far = ~(finger_d[:, designated] <= cfg.functional_epsilon)  # (n, designated)
    functional = ~far.any(axis=1) if has_functional else np.ones(len(finger_d), bool)
    return finger_d, far, functional


def _bad_directions(cfg: VerifyConfig, disp, rot, pushed=None) -> tuple[np.ndarray, np.ndarray]:
    """(n, D) each: the directions pushed (``pushed``, default all) in which the object moved too far (NaN
    counts as too far) or, if judged, turned too far; and those in which it was thrown (:func:`ejections`, a subset)."""
    bad_dir = ~(disp < cfg.max_displacement)
    if cfg.max_rotation_deg is not None:
        bad_dir |= ~(rot < cfg.max_rotation_deg)
    if pushed is not None:
        bad_dir &= pushed
    return bad_dir, ejections(disp, cfg, pushed)


def stability_failures(cfg: VerifyConfig, bad_dir, thrown) -> list[str]:
    """Per grasp, what :func:`_bad_directions` found (``bad_dir``, ``thrown`` (n, D)) as failure text:
    "unstable:+x,+y" and ";ejected:..." where thrown, "" where stable."""
    out = []
    for i in range(len(bad_dir)):
        why = []
        if bad_dir[i].any():
            why.append("unstable:" + ",".join(d for c, d in enumerate(cfg.directions) if bad_dir[i, c]))
        if thrown[i].any():
            why.append("ejected:" + ",".join(d for c, d in enumerate(cfg.directions) if thrown[i, c]))
        out.append(";".join(why))
    return out


def judge(cfg: VerifyConfig, fingers, designated_fingers, has_set, disp, rot, pen, finger_d, avoid_d, pushed=None) -> dict:
    """Per-grasp results (the module docstring's arrays, less ``grasp_index``) from what a batch measured:
    ``disp``, ``rot`` (n, D) per direction, ``pen`` (n,), ``finger_d`` (n, F) per hand finger (``fingers``),
    ``avoid_d`` (n,), ``pushed`` (n, D) the directions pushed (default all: verify.early_exit leaves a grasp's
    directions after its first failed one unpushed); ``has_set``: whether the object has a functional region, an
    avoidance region (and a surface)."""
    n = len(disp)
    pushed = np.ones(np.shape(disp), bool) if pushed is None else np.asarray(pushed, bool)
    bad_dir, thrown = _bad_directions(cfg, disp, rot, pushed)
    stable, ejected = ~bad_dir.any(axis=1), thrown.any(axis=1)
    why_unstable = stability_failures(cfg, bad_dir, thrown)
    finger_d, far, functional = region_check(cfg, fingers, designated_fingers, has_set[SET_FUNCTIONAL], finger_d)
    designated = [f for f in designated_fingers if f in fingers]  # far's columns
    if has_set[SET_AVOID]:
        avoid = avoid_d <= cfg.avoid_margin
    else:
        avoid_d, avoid = np.full(n, np.nan), np.zeros(n, bool)
    pen_ok = np.ones(n, bool) if cfg.max_penetration is None else pen <= cfg.max_penetration
    failure = []
    for i in range(n):
        why = [why_unstable[i]] if why_unstable[i] else []
        if not functional[i]:
            why.append("not_functional:" + ",".join(f for j, f in enumerate(designated) if far[i, j]))
        if avoid[i]:
            why.append("avoid_contact")
        if not pen_ok[i]:
            why.append("penetration")
        failure.append(";".join(why))
    return {"success": stable & ~ejected & functional & ~avoid & pen_ok, "stable": stable, "functional": functional, "avoid_contact": avoid,
            "displacement": disp, "rotation": rot, "penetration": pen.astype(np.float64), "finger_distance": finger_d,
            "avoid_distance": avoid_d.astype(np.float64), "failure": failure_array(failure),
            "ejected": ejected, "second_opinion": np.full(n, OPINION_NONE, np.int8),  # asked afterwards, if at all
            "pushed": pushed}


# ----------------------------------------------------------------------------------- job
# ----------------------------------------------------------------------------------- results
@dataclasses.dataclass
class VerifyResults:
    """Verdicts of a grasp set (format in the module docstring), joined to it by the grasp file's SHA-256."""

    meta: dict
    arrays: dict

    def __post_init__(self):
        if "second_opinion" not in self.arrays and "success" in self.arrays:  # verdicts made without one: none asked
            self.arrays["second_opinion"] = np.full(len(self.arrays["success"]), OPINION_NONE, np.int8)
        if "pushed" not in self.arrays and "displacement" in self.arrays:  # made without verify.early_exit: all pushed
            self.arrays["pushed"] = np.ones(np.shape(self.arrays["displacement"]), bool)

    def __len__(self) -> int:
        return len(self.arrays["success"])

    def check_for(self, grasps_path: str, where: str):
        """Refuse results that were not made from the grasp set ``grasps_path`` (by its SHA-256)."""
        from .npz_io import sha256_file

        want = self.meta.get("sha256")
        if want and want != sha256_file(grasps_path):
            raise CordexError(where, f"these results are of another grasp set than {grasps_path} (its SHA-256 differs)")
        return self

    def save(self, path: str):
        arrays = {k: self.arrays[k] for k in RESULT_ARRAYS}
        arrays["failure"] = failure_array(arrays["failure"])  # as wide as its own longest: the bytes do not depend on the batches
        atomic_savez(path, meta=np.array(json.dumps(self.meta)), **arrays)

    @staticmethod
    def load(path: str) -> "VerifyResults":
        v1 = RESULT_ARRAYS[:-3]  # version 1 had no "ejected", versions 1 and 2 no "second_opinion", 1-3 no "pushed"
        meta, arrays = load_npz_with_meta(path, v1, FORMAT, VERSION, "verification results")
        version = int(meta.get("version", 0))
        try:
            with np.load(path, allow_pickle=False) as z:
                for key, since in (("ejected", 2), ("second_opinion", 3), ("pushed", 4)):
                    if version >= since:
                        if key not in z.files:
                            raise CordexError(path, f"verification results lack the array {key}")
                        arrays[key] = z[key]
            if version < 2:  # derived from the displacements under the file's own protocol
                arrays["ejected"] = ejections(arrays["displacement"], meta.get("protocol")).any(axis=-1)
        except CordexError:
            raise
        except (OSError, ValueError, TypeError, AttributeError) as e:
            raise CordexError(path, f"not readable verification results ({str(e).splitlines()[0][:160] if str(e) else type(e).__name__})") from None
        res = VerifyResults(meta, arrays)  # version 1 and 2 files: no second opinion was asked
        n = len(res)
        for k in RESULT_ARRAYS:
            if len(res.arrays[k]) != n:
                raise CordexError(path, f"array '{k}' has {len(res.arrays[k])} rows, expected {n}")
        return res

    @staticmethod
    def concat(parts: list["VerifyResults"], meta: dict) -> "VerifyResults":
        res = {k: np.concatenate([p.arrays[k] for p in parts]) for k in RESULT_ARRAYS}
        order = np.argsort(res["grasp_index"], kind="stable")
        return VerifyResults(meta, {k: v[order] for k, v in res.items()})

    def counts(self) -> dict:
        a = self.arrays
        return {"grasps": len(self), "stable": int(a["stable"].sum()), "functional": int(a["functional"].sum()),
                "avoid_contact": int(a["avoid_contact"].sum()), "success": int(a["success"].sum()), "ejected": int(a["ejected"].sum()),
                "second_opinion_rejected": int((a["second_opinion"] == OPINION_REJECTED).sum()),
                "overflowed": int(np.char.startswith(np.asarray(a["failure"]).astype(str), OVERFLOW_PREFIX).sum())}


def _resolve_hand(meta: dict, hand_arg: str | None, grasps_path: str):
    """(hand model, built-in name or None, hand file or None) for a grasp set."""
    from .hands import BUILTIN, load_hand

    name = meta.get("hand")
    if hand_arg is not None:
        h = load_hand(hand_arg)
        if name and h.name != name:
            raise CordexError(grasps_path, f"grasps are for hand '{name}', not '{h.name}'")
        return h, (hand_arg if hand_arg in BUILTIN else None), (None if hand_arg in BUILTIN else hand_arg)
    src = meta.get("hand_source", "builtin")
    if name in BUILTIN and src == "builtin":
        return load_hand(name), name, None
    if src and os.path.exists(src):
        return load_hand(src), None, src
    raise CordexError(grasps_path, f"hand '{name}' is not built in and its source '{src}' is missing; pass --hand")


def _batches(object_index: np.ndarray, batch: int) -> list[np.ndarray]:
    """Grasp indices in batches of at most ``batch``: the grasps in object order (then in index
    order) cut in turn, so that a batch spans as many objects as fit."""
    order = np.argsort(np.asarray(object_index), kind="stable")
    return [order[i:i + batch] for i in range(0, len(order), batch)]


def pack_sets(sizes, batch: int) -> list[list[int]]:
    """Consecutive groups of items (``sizes[i]`` grasps each) of at most ``batch`` grasps, filled in
    order: a group takes items while they fit; an item larger than a batch is a group of its own."""
    groups, total = [], 0
    for i, n in enumerate(sizes):
        if not groups or total + int(n) > batch:
            groups.append([])
            total = 0
        groups[-1].append(i)
        total += int(n)
    return groups


def world_objects(grasp_object, worlds: int) -> np.ndarray:
    """The objects of a model's worlds for a batch of grasps on objects ``grasp_object`` (n,) (0 .. k - 1, each
    used) run in turn on ``worlds`` worlds (at least one per object, at most one per grasp): each object's share
    in proportion to its grasps (largest remainder), its worlds consecutive."""
    counts = np.bincount(np.asarray(grasp_object, np.int64))
    n, k = int(counts.sum()), len(counts)
    total = min(max(int(worlds), k), n)
    alloc = np.maximum(1, (total * counts) // n)
    while alloc.sum() < total:  # the object with the most grasps per world takes the next world
        alloc[np.argmax(np.where(alloc < counts, counts / alloc, -1.0))] += 1
    while alloc.sum() > total:  # the 1-world minimum overshot: take from the best served
        alloc[np.argmax(np.where(alloc > 1, alloc / counts, -1.0))] -= 1
    return np.repeat(np.arange(k), alloc)


def default_batch(device) -> int:
    """Grasps per batch unless ``verify.batch`` says: 4096 on a GPU; 128 on the CPU, where a step's
    fixed cost (some 380 kernel launches) stops mattering against the worlds' own work (see
    ``benchmarks/bench_verify_mixed.py``)."""
    return 4096 if wp.get_device(device).is_cuda else 128


def verify_shards(sets: list[dict], batch: int, key_prefix: str = "", hand: str | None = None, hand_file: str | None = None,
                  hand_usd: str | None = None, clamp: bool = False) -> list:
    """The Verify stage's shards: grasp sets in order, whole, packed into shards of at most ``batch``
    grasps (:func:`pack_sets`), each verified in batches that span the objects of its sets.

    ``sets``: each ``grasps`` (a grasp file), ``indices`` (its grasps to verify), ``objects``
    ({object id: object file} of those grasps), ``output`` (their results file), and optionally
    ``record`` (grasp indices to record) and ``recordings`` ({grasp index: path}); paths are
    relative to the job's root. Keys are ``key_prefix`` and the shard's number."""
    from .jobs import Shard

    shards = []
    for b, group in enumerate(pack_sets([len(s["indices"]) for s in sets], batch)):
        mine = [{"grasps": s["grasps"], "indices": [int(i) for i in s["indices"]], "objects": dict(s["objects"]),
                 "output": s["output"], "record": [int(i) for i in s.get("record") or []],
                 "recordings": dict(s.get("recordings") or {})} for s in (sets[i] for i in group)]
        args = {"hand": hand, "hand_file": hand_file, "hand_usd": hand_usd, "batch": int(batch), "clamp": bool(clamp), "sets": mine}
        inputs = [x for s in mine for x in (s["grasps"], *s["objects"].values())] + [hand_usd] + ([hand_file] if hand_file else [])
        outputs = [x for s in mine for x in (s["output"], *s["recordings"].values())]
        shards.append(Shard(key=f"{key_prefix}{b:05d}", args=args, inputs=tuple(dict.fromkeys(inputs)), outputs=tuple(outputs),
                            size=sum(len(s["indices"]) for s in mine), gpu=1.0))
    return shards


def results_meta(cfg: VerifyConfig, hand, gs, grasps_path: str, out: str, sha: str, designated: dict) -> dict:
    """The meta of a results file ``out`` of grasp set ``grasps_path`` (path written relative to ``out``)."""
    return {"format": FORMAT, "version": VERSION, "protocol": cfg.to_dict(), "directions": list(cfg.directions),
            "hand": hand.name, "fingers": list(hand.fingers),
            "grasps": os.path.relpath(os.path.abspath(grasps_path), os.path.dirname(os.path.abspath(out))), "sha256": sha,
            "objects": [{"id": o["id"], "name": o.get("name"), "sha256": o.get("sha256"),
                         "designated_fingers": designated.get(o["id"])} for o in gs.meta["objects"]],
            "ejection_bound": [round(float(b), 6) for b in ejection_bound(cfg)]}


def check_grasp_objects(gs, grasps_path: str, object_ids=None) -> dict:
    """Object files of a grasp set: {object id: path}, each existing and, where the grasp set
    recorded it, with the same SHA-256 and object name (so that grasps are verified against the
    object they were made for)."""
    from .npz_io import sha256_file
    from .scenes.object_usd import read_object_usd

    out = {}
    for o in gs.meta["objects"]:
        if object_ids is not None and o["id"] not in object_ids:
            continue
        p = o.get("path")
        if not p or not os.path.isfile(p):
            raise CordexError(grasps_path, f"object file of object '{o['id']}' ('{p}') is missing")
        if o.get("sha256") and sha256_file(p) != o["sha256"]:
            raise CordexError(p, f"changed since the grasps of '{o['id']}' in {grasps_path} were made (its SHA-256 differs)")
        if not o.get("sha256"):
            name = read_object_usd(p).name
            if name != o.get("name", name):
                raise CordexError(grasps_path, f"object '{o.get('name')}' points to {p}, which holds '{name}'")
        out[o["id"]] = p
    return out


def verify_shard(ctx, shard, settings) -> dict:
    """Shard function of the Verify stage (shards from :func:`verify_shards`): the grasps of its
    grasp sets in batches of up to ``batch`` grasps, each batch one :class:`MixedVerifier` whose
    worlds hold the objects of their grasps (one model of a batch's objects, reused by the next
    batch if it holds the same), then one results file per set, its grasps in index order.

    ``args``: ``hand`` (built-in name) or ``hand_file``, ``hand_usd`` (relative paths), ``batch``,
    ``clamp``, and ``sets`` (see :func:`verify_shards`)."""
    from .config import from_dict
    from .grasps import GraspSet
    from .hands import load_hand
    from .npz_io import sha256_file
    from .scenes.object_usd import read_object_usd
    from .warp_setup import init_warp

    a = shard.args
    cfg = from_dict(VerifyConfig, settings["verify"], "verify settings")
    device = init_warp(ctx.device)
    hand = load_hand(a["hand"]) if a.get("hand") else load_hand(ctx.path(a["hand_file"]))
    hand_usd = ctx.path(a["hand_usd"])
    batch = int(a["batch"])
    objects, slot_of, sets = [], {}, []  # objects: (file, asset, id), one entry per object file
    rows = {"set": [], "index": [], "slot": [], "root_pos": [], "root_quat": [], "q": []}
    for k, s in enumerate(a["sets"]):
        gpath = ctx.path(s["grasps"])
        gs = GraspSet.load(gpath).within_limits(hand, gpath, a.get("clamp", False))
        idx = np.asarray(s["indices"], np.int64)
        ids = gs.object_ids
        oid = [ids[o] for o in gs.arrays["object_index"][idx]]
        for i in dict.fromkeys(oid):
            rel = s["objects"][i]
            if rel not in slot_of:
                slot_of[rel] = len(objects)
                objects.append((ctx.path(rel), read_object_usd(ctx.path(rel)), i))
        sets.append((gpath, gs, idx))
        rows["set"] += [k] * len(idx)
        rows["index"] += idx.tolist()
        rows["slot"] += [slot_of[s["objects"][i]] for i in oid]
        for key in ("root_pos", "root_quat", "q"):
            rows[key].append(gs.arrays[key][idx])
    slot = np.asarray(rows["slot"], np.int64)
    grasp = {key: np.concatenate(rows[key]) for key in ("root_pos", "root_quat", "q")}
    where = {(k, i): j for j, (k, i) in enumerate(zip(rows["set"], rows["index"]))}  # (set, grasp index) -> row
    rec = {where[(k, int(i))]: (k, int(i)) for k, s in enumerate(a["sets"]) for i in s.get("record") or []}
    parts, t_sim, t_build, v, v_key, most_worlds = [], 0.0, 0.0, None, None, 0
    if cfg.backend == Backend.MUJOCO_WARP:  # MuJoCo's own contacts: each batch holds one object's grasps
        chunks = [g[i:i + batch] for o in dict.fromkeys(slot.tolist()) for g in [np.nonzero(slot == o)[0]]
                  for i in range(0, len(g), batch)]
    else:
        chunks = [np.arange(c, min(c + batch, len(slot))) for c in range(0, len(slot), batch)]
    for rows_c in chunks:
        used = list(dict.fromkeys(slot[rows_c].tolist()))  # this batch's objects, in order of first use
        local = np.array([used.index(o) for o in slot[rows_c].tolist()], np.int64)
        # the worlds' objects: one world per grasp, or verify.worlds running the grasps in turn
        turns = cfg.worlds is not None and cfg.worlds < len(rows_c)
        wo = world_objects(local, cfg.worlds) if turns else local
        key = (tuple(used), tuple(wo.tolist()))
        if key != v_key:
            v = None  # free the last model first
            t = time.perf_counter()
            v = MixedVerifier(hand, hand_usd, [objects[o][:2] for o in used], wo, cfg, device)
            t_build += time.perf_counter() - t
            v_key, most_worlds = key, max(most_worlds, v.worlds)
        want = [j for j, r in enumerate(rows_c.tolist()) if r in rec]
        t = time.perf_counter()
        res = v.run(grasp["root_pos"][rows_c], grasp["root_quat"][rows_c], grasp["q"][rows_c], record=want, grasp_object=local)
        t_sim += time.perf_counter() - t
        for j, recd in res.pop("recordings", {}).items():
            k, gi = rec[int(rows_c[j])]
            path = ctx.path(a["sets"][k]["recordings"][str(gi)])
            os.makedirs(os.path.dirname(path), exist_ok=True)
            obj = objects[slot[rows_c[j]]][0]
            atomic_savez(path, hand=np.array(hand.name), grasp_index=np.array(gi),
                         object=np.array(os.path.relpath(obj, os.path.dirname(path))), **recd)
        parts.append(res)
    back = np.argsort(np.concatenate(chunks), kind="stable")  # the batches' rows back in row order
    res = {k: np.concatenate([p[k] for p in parts])[back] for k in parts[0]}
    set_of = np.asarray(rows["set"])
    counts = {}
    for k, (s, (gpath, gs, idx)) in enumerate(zip(a["sets"], sets)):
        mine = np.nonzero(set_of == k)[0]
        out = ctx.path(s["output"])
        sub = gs.select(idx)
        designated = {o["id"]: list(objects[slot_of[s["objects"][o["id"]]]][1].designated_fingers) for o in sub.meta["objects"]}
        meta = results_meta(cfg, hand, sub, gpath, out, sha256_file(gpath), designated)
        r = VerifyResults.concat([VerifyResults({}, {"grasp_index": idx, **{key: arr[mine] for key, arr in res.items()}})], meta)
        r.save(out)
        for key, n in r.counts().items():
            counts[key] = counts.get(key, 0) + n
    return {**counts, "objects": [o[2] for o in objects], "batches": len(parts), "worlds": most_worlds, "simulate_seconds": round(t_sim, 4),
            "build_seconds": round(t_build, 4), "ejection_bound_m": [round(float(b), 6) for b in ejection_bound(cfg)]}


def verify_job(cfg: VerifyConfig, shards: list) -> "StageJob":  # noqa: F821
    from .jobs import StageJob

    return StageJob(name="verify", settings={"verify": cfg.to_dict()}, shards=tuple(shards), fn=verify_shard, unit="grasps",
                    defaults={"verify": VerifyConfig().to_dict()})


def verify_grasp_set(grasps_path: str, out: str, cfg: VerifyConfig | None = None, device=None, batch: int | None = None,
                     hand: str | None = None, record: list[int] | None = None, restart: bool = False,
                     progress=None, executor=None, clamp: bool = False, warn=None) -> dict:
    """Verify every grasp of a grasp set into the results file ``out`` (.npz), resumably.

    The grasps are verified in batches of ``batch`` grasps (``verify.batch``, else
    :func:`default_batch`) in object order, so a batch spans as many objects as fit (each world holds
    its grasp's object, :class:`MixedVerifier`); the results do not depend on the batching. Finished
    batches are kept in ``<out>.parts/`` (each written atomically and recorded with the hashes of the
    grasp set, hand and objects it was made from) until every batch is done; a killed run picks up there; a run with other settings is refused unless
    ``restart``; the results file appears, whole, at the end."""
    import dataclasses as dc
    import shutil

    from .grasps import GraspSet
    from .hands import export_hand
    from .jobs import Ledger, check_settings, removed_if_nothing_done, run_stage
    from .npz_io import sha256_file
    from .scenes.object_usd import read_object_usd
    from .warp_setup import init_warp

    cfg = cfg or VerifyConfig()
    if batch is not None:
        cfg = dc.replace(cfg, batch=int(batch))
    if not out.endswith(".npz"):
        raise CordexError(out, "results are .npz files")
    if os.path.isdir(out):
        raise CordexError(out, "is a folder; results are a file")
    device = init_warp(device)
    gs = GraspSet.load(grasps_path)
    h, builtin, hand_file = _resolve_hand(gs.meta, hand, grasps_path)
    arr = gs.arrays
    if arr["q"].shape[1] != h.dof:
        raise CordexError(grasps_path, f"grasps have {arr['q'].shape[1]} joints, hand '{h.name}' has {h.dof}")
    if gs.meta.get("actuated") and list(gs.meta["actuated"]) != list(h.actuated):
        raise CordexError(grasps_path, f"joint names {gs.meta['actuated']} do not match hand '{h.name}' {list(h.actuated)}")
    n = len(gs)
    if n == 0:
        raise CordexError(grasps_path, "holds no grasps")
    gs.within_limits(h, grasps_path, clamp, warn)  # refused here; with clamp, each shard clamps what it reads
    oi = arr["object_index"].astype(np.int64)
    objects = gs.meta["objects"]
    paths = check_grasp_objects(gs, grasps_path, {objects[o]["id"] for o in np.unique(oi)})
    for o in np.unique(oi):
        if read_object_usd(paths[objects[o]["id"]]).mass <= 0:
            raise CordexError(paths[objects[o]["id"]], "object has no mass")
    bsize = int(cfg.batch or default_batch(device))
    rec = sorted(set(int(i) for i in (record or [])))
    if rec and (rec[0] < 0 or rec[-1] >= n):
        raise CordexError(f"--record {','.join(map(str, rec))}", f"out of range: the grasp set holds {n} grasps")
    parts = out + ".parts"
    led = Ledger.read(parts, "job.json", "cordex-verify-job", 1, "verification job")
    rec_dir = os.path.splitext(out)[0] + ".recordings"
    t0 = time.perf_counter()
    with removed_if_nothing_done(led), led.lock():
        if restart:
            led.forget("verify")
        hand_usd = hand_file if hand_file and hand_file.endswith((".usd", ".usda", ".usdc")) else None
        export_usd = hand_usd is None
        if export_usd:
            hand_usd = os.path.join(parts, f"{h.name}.usda")
        rel = lambda p: os.path.relpath(os.path.abspath(p), led.root)  # noqa: E731
        sets = []
        for b, idx in enumerate(_batches(oi, bsize)):
            mine = set(idx.tolist())
            want = [i for i in rec if i in mine]
            sets.append({"grasps": rel(grasps_path), "indices": idx.tolist(),
                         "objects": {objects[o]["id"]: rel(paths[objects[o]["id"]]) for o in dict.fromkeys(oi[idx].tolist())},
                         "output": os.path.join("shards", f"batch_{b:05d}.npz"), "record": want,
                         "recordings": {str(i): rel(os.path.join(rec_dir, f"grasp_{i:05d}.npz")) for i in want}})
        # each batch is a set of bsize grasps (the last one fewer), so a shard of its own
        shards = verify_shards(sets, bsize, hand=builtin, hand_file=rel(hand_file) if hand_file else None, hand_usd=rel(hand_usd),
                               clamp=clamp)
        job = verify_job(cfg, shards)
        hint = "rerun with --restart or pick another --out"
        check_settings(led, job, hint)  # before anything is written
        if export_usd and not os.path.exists(hand_usd):
            export_hand(h, "usd", hand_usd)
        res = run_stage(led, job, executor, device, progress, redo_hint=hint)
        merged = VerifyResults.concat([VerifyResults.load(os.path.join(parts, s.outputs[0])) for s in shards],
                                      results_meta(cfg, h, gs, grasps_path, out, sha256_file(grasps_path),
                                                   {o["id"]: list(read_object_usd(paths[o["id"]]).designated_fingers)
                                                    for o in objects if o["id"] in paths}))
        if not np.array_equal(merged.arrays["grasp_index"], np.arange(n)):
            raise CordexError(parts, "finished batches do not cover the grasp set; rerun with --restart")
        merged.save(out)
        shutil.rmtree(parts, ignore_errors=True)  # while the lock is held: nobody starts there in between
    simulated = res.items_run
    sim = sum(res.summaries[k].get("simulate_seconds", 0.0) for k in res.ran_keys)
    return {**merged.counts(), "out": out, "simulated": simulated, "resumed": n - simulated, "batches": len(shards),
            "device": str(device), "grasps_per_s": round(simulated / sim, 2) if sim > 0 else None,
            "seconds": round(time.perf_counter() - t0, 3), "simulate_seconds": round(sim, 3),
            # the largest model's worlds (verify.worlds: fewer than a batch's grasps run them in turn)
            "worlds": max((res.summaries[k].get("worlds", 0) for k in res.ran_keys), default=0) or None,
            "ejection_bound_m": merged.meta["ejection_bound"],
            "recordings": [os.path.join(rec_dir, f"grasp_{i:05d}.npz") for i in rec]}


def load_results(path: str) -> tuple[dict, dict]:
    """(meta, arrays) of a verification results file."""
    r = VerifyResults.load(path)
    return r.meta, r.arrays


__all__ = ["VerifyConfig", "VerifyMode", "Backend", "Direction", "Verifier", "MixedVerifier", "VerifyResults", "verify_grasp_set",
           "verify_job", "verify_shard", "verify_shards", "pack_sets", "default_batch", "load_results", "DIRECTIONS", "push_reach",
           "ejection_bound", "ejections", "describe_ejections", "judge", "stability_failures", "failure_array", "EJECTION_SAFETY",
           "Closing", "closing_sense", "closing_ends", "OPINION_NONE", "OPINION_REJECTED", "OPINION_ACCEPTED"]
