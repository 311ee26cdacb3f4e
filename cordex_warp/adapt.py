"""Physics-informed grasp adaptation (the "Adapt" stage): batched annealed optimisation.

Given a hand, objects and a contact set per object, :class:`Adapter` initialises N grasps per
object at the candidate contacts (fingertip pads of a near-open pre-shape fitted to the targets,
the lowest-energy of several starts, see :meth:`Adapter.initial_grasps`), then runs the
DexGraspNet-style optimiser of
:mod:`cordex_warp.kernels.optimize` on the energy of :mod:`cordex_warp.kernels.losses`:
RMS-normalised gradient steps, Metropolis acceptance under an annealed temperature, and at every
step a resampling of which candidate each finger targets (object side: weighted by confidence;
hand side: any candidate point on the finger's middle or distal link), so the optimisation itself
resolves ambiguous transfers. All objects of a call share one launch. Deterministic for a seed
on the CPU.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import warp as wp

from .config import setting, validate
from .errors import CordexError
from .geometry import ObjectBatch
from .grasps import ARRAYS as GRASP_ARRAYS
from .hands.model import SEGMENTS
from .kernels.fk import HandArrays, forward_kinematics, full_joint_q
from .kernels.losses import TERMS, EnergyData, EnergyModel, energy_and_gradient, energy_data, grasp_energy, grasp_metrics
from .kernels.optimize import _accept, _resample, _step_q, _step_quat, _step_vec3, _tick
from .transforms import axis_angle_quat, mat_to_quat, quat_to_mat, rotation_between, xyzw_to_wxyz

# Measured on every category's default object, both hands, 24 grasps each (CPU, 300 iterations):
# against stab 30 / aux 10 / pen 1000, these pull the palm and the free fingers onto the object
# with the designated fingers on their targets, and 16-20 % instead of 5-10 % of the grasps pass
# verification (benchmarks/NOTES_adapt.md). The prior stays the strongest term near its target.
# aux 1500 / pen 6000 keep the palm out of a pinched 5 cm box (2 -> 12 of 16 Inspire grasps touch
# without interpenetrating) but fewer grasps hold (Inspire 62 -> 50 of 216, Shadow 60 -> 36 of 192).
DEFAULT_WEIGHTS = {"prior": 1.0e5, "stab": 1000.0, "aux": 3000.0, "joint": 10.0, "pen": 3000.0, "spen": 10.0, "fc": 0.0, "pre": 0.0,
                   "touch": 0.0, "sqz": 0.0}
PALM_CLEARANCE = 0.02  # m: a power-grasp start's palm target at least this far from every finger's target
DEFAULT_ALPHA = 2.0e-4  # m^2: a 90 degree normal mismatch costs as much as a 1.4 cm offset


@dataclass(kw_only=True)
class AdaptConfig:
    """Settings of the Adapt stage (``--set adapt.KEY=VALUE``)."""

    SECTION: ClassVar[str] = "adapt"
    num: int = setting(4, min=1, max=65536, help="grasps returned per object")
    iterations: int = setting(300, min=0, help="optimiser iterations")
    oversample: int = setting(2, min=1, max=64, help="optimise this many times --num grasps per object and keep --num: "
                              "those whose fingers with targets touch without interpenetrating first, then the lowest energy")
    num_samples: int = setting(2048, min=16, option="--samples", help="object surface samples for the penetration term")
    seed: int = setting(0, min=0, help="random seed (starts, candidate resampling, Metropolis)")
    step_size: float = setting(0.01, min=0, min_exclusive=True, cli=False,
                               help="initial RMS-normalised step: metres, radians, quaternion units")
    step_decay: float = setting(0.95, min=0, max=1, cli=False, help="step decay factor, 60 times over the run")
    temperature: float = setting(18.0, min=0, cli=False, help="initial Metropolis temperature (energy units)")
    temp_decay: float = setting(0.95, min=0, max=1, cli=False, help="temperature decay factor, 200 times over the run")
    # DexGraspNet: 0.98; a shorter memory converges faster at a few hundred iterations
    ema: float = setting(0.9, min=0, max=1, cli=False, help="EMA factor of the squared gradient")
    switch_prob: float = setting(0.5, min=0, max=1, cli=False, help="probability per step of resampling a finger's candidate")
    contact_segments: tuple = setting(("middle", "distal"), items=None, cli=False,
                                      help="links whose candidate points a finger may contact with (middle, distal)")
    switch_until: float = setting(0.75, min=0, max=1, cli=False, help="fraction of the iterations after which candidates stay fixed")
    init_close: tuple[float, ...] = setting((0.0, 0.5), cli=False, help="pre-shapes: the open pose closed by a fraction in this range")
    init_offset: float = setting(0.02, min=0, cli=False, help="metres: normal offset of the second correspondence of each pad")
    init_lift: float = setting(0.005, min=0, cli=False, help="metres: the start is lifted this far off the surface")
    joint_jitter: float = setting(0.1, min=0, cli=False, help="radians: noise on the pre-shape's joints")
    init_candidates: int = setting(16, min=1, cli=False, help="starts tried per grasp; the one of lowest energy is optimised")
    # Measured (benchmarks/NOTES_adapt.md, "Power starts"): with designated_weight 4, Inspire 30 -> 40 and Shadow
    # 18 -> 34 of 72 on the default objects, 19 -> 30 and 10 -> 28 on held-out ones
    init_palm: float = setting(0.5, min=0, max=1, cli=False,
                               help="fraction of the starts tried per grasp that also put the palm on the object (a power "
                                    "grasp): where the ray from the centre of the other fingers' targets along minus their "
                                    "mean normal leaves the object, facing it; with pre-shapes closed by init_palm_close")
    init_palm_close: tuple[float, ...] = setting((0.3, 0.9), cli=False,
                                                 help="power-grasp starts: the open pose closed by a fraction in this range")
    close_gap: float | None = setting(0.0005, min=0, cli=False, help="metres: after optimising, close every finger until "
                                      "within this of the surface (none: off)")
    close_step: float = setting(0.002, min=0, min_exclusive=True, cli=False, help="radians: the smallest closing step")
    close_steps: int = setting(48, min=0, cli=False, help="at most this many closing steps")
    select_contact: float = setting(0.002, min=0, cli=False, help="metres: with oversample, a finger with a target touches within this")
    select_penetration: float = setting(0.001, min=0, cli=False, help="metres: with oversample, interpenetration below this passes")
    pregrasp_fraction: float = setting(0.25, min=0, max=1, cli=False,
                                       help="the pre-grasp (the pre term, the selection's check): the closing joints that "
                                            "squeeze (the verifier's) opened this far towards the open pose (the verifier's "
                                            "start, verify.open_fraction)")
    select_open_penetration: float | None = setting(0.001, min=0, cli=False,
                                                    help="metres: with oversample, the pre-grasp's interpenetration must stay "
                                                         "below this (none: not checked)")
    # the thumb touching predicts a verified success best of what the adaptation reports (benchmarks/NOTES_adapt.md,
    # seventh session); measured small set, oversample 2: Inspire 7 -> 7, Shadow 8 -> 9 of 32
    select_touch: float | None = setting(0.002, min=0, cli=False,
                                         help="metres: with oversample, after the pre-grasp check prefer grasps whose thumb, "
                                              "then whose most fingers, touch: a finger touches when its closest contact "
                                              "candidate is within this of the surface (none: not checked)")
    weights: dict = setting(factory=lambda: dict(DEFAULT_WEIGHTS), cli=False,
                            help="energy term weights: prior, stab, aux, joint, pen, spen, fc, pre, touch, sqz (each per "
                                 "unit of its term: m^2, m, m, rad, m, m, 1, m, m, 1)")
    fc_palm: float = setting(1.0, min=0, cli=False, help="weight of the palm's centre among the contacts of the force-closure "
                             "term (each finger counts 1)")
    fc_length: float = setting(0.05, min=0, min_exclusive=True, cli=False,
                               help="metres: length scale of the torques in the force-closure term")
    squeeze_contact: float = setting(0.005, min=0, min_exclusive=True, cli=False,
                                     help="metres: in the squeeze term (sqz), a finger whose closest contact candidate, or a "
                                          "palm point, is this close to the surface pushes or reacts")
    squeeze_floor: float = setting(0.001, min=0, min_exclusive=True, cli=False,
                                   help="metres: added to the sum of the fingers' pushes in the squeeze term's denominator")
    alpha: float = setting(DEFAULT_ALPHA, min=0, cli=False, help="m^2: weight of the normal mismatch in the contact prior")
    designated_weight: float = setting(4.0, min=0, min_exclusive=True, cli=False,
                                       help="the contact prior of each object's designated fingers counts this many times "
                                            "that of the other fingers with targets (where no other finger has one: 1)")
    # A demonstration's five-finger layout may be out of the robot hand's reach together (the aerosol can's:
    # index on the actuator, the others 6-13 cm lower): with a quadratic prior the hand settles between
    # the targets and the designated finger misses its region. Measured (benchmarks/NOTES_adapt.md, 8
    # grasps x 9 categories): at 0.02 the aerosol can 0 -> 3-8 / 8, Shadow 13 -> 16-25 / 72 on the default
    # objects, Inspire unchanged; on held-out objects neither hand gains (19 -> 20, 12 -> 13): off by default
    prior_scale: float | None = setting(None, min=0, min_exclusive=True, cli=False,
                                        help="m: the prior of the fingers that are not designated is quadratic within "
                                             "this of their target and logarithmic beyond (s (1 + log(x / s)), s its "
                                             "square): a pull fading as 1 / distance, so that a target out of reach gives "
                                             "way to the designated fingers' (none: quadratic, as the paper)")
    objects_per_shard: int = setting(16, min=1, cli=False, help="objects adapted together in one launch (one shard of the job)")
    allow_missing: bool = setting(False, help="go on when a contacts file marks a designated finger as missing (the "
                                  "transfer found no correspondence for it): it gets no target")

    def __post_init__(self):
        validate(self)
        for name in ("init_close", "init_palm_close"):
            v = getattr(self, name)
            if len(v) != 2 or not 0 <= v[0] <= v[1] <= 1:
                raise CordexError(f"adapt.{name}", "needs two fractions 0 <= a <= b <= 1")
        bad = [s for s in self.contact_segments if s not in SEGMENTS]
        if bad or not self.contact_segments:
            raise CordexError("adapt.contact_segments", f"choose among {', '.join(SEGMENTS)}")
        for k, v in self.weights.items():
            if k not in TERMS:
                raise CordexError(f"adapt.weights.{k}", f"unknown energy term (terms: {', '.join(TERMS)})")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise CordexError(f"adapt.weights.{k} {v!r}", "must be a number >= 0")

    @property
    def step_every(self) -> int:
        """Decay the step 60 times over the run (to 5 % of the initial step). DexGraspNet decays
        every 50 of its 6000 iterations; at a few hundred iterations that would stop the hand
        long before it reaches its targets."""
        return max(1, self.iterations // 60)

    @property
    def temp_every(self) -> int:  # DexGraspNet: every 30 of 6000
        return max(1, self.iterations // 200)


def _candidate_tables(hand, contact_sets, objects, segments=("middle", "distal")):
    """Object candidates (O, F, K) and their CDFs; hand candidate indices per finger."""
    F = len(hand.fingers)
    K = max(1, max(cs.max_candidates for cs in contact_sets))
    O = len(contact_sets)
    pos = np.zeros((O, F, K, 3))
    nrm = np.zeros((O, F, K, 3))
    nrm[..., 2] = 1.0
    cdf = np.ones((O, F, K))
    count = np.zeros((O, F), np.int32)
    for o, cs in enumerate(contact_sets):
        for f, c in cs.fingers.items():
            if f not in hand.fingers:
                raise CordexError(f"contacts for '{objects[o]}'", f"finger '{f}' is not a finger of hand '{hand.name}' "
                                  f"({', '.join(hand.fingers)})")
            fi, k = hand.fingers.index(f), len(c["confidence"])
            pos[o, fi, :k], nrm[o, fi, :k] = c["position"], c["normal"]
            w = np.asarray(c["confidence"], np.float64)
            cdf[o, fi, :k] = np.cumsum(w) / w.sum()
            count[o, fi] = k
    start, idx = [0], []
    base = hand.point_slices["contact"].start
    for fi in range(F):
        seg_ok = np.isin(hand.contacts.segment, [SEGMENTS.index(x) for x in segments])
        sel = np.nonzero((hand.contacts.finger == fi) & seg_ok)[0]
        if len(sel) == 0:
            raise CordexError(f"hand '{hand.name}'", f"finger '{hand.fingers[fi]}' has no contact candidates")
        idx.extend((base + sel).tolist())
        start.append(len(idx))
    return pos, nrm, cdf, count, np.array(start, np.int32), np.array(idx, np.int32)


class Adapter:
    """Batched adaptation of one hand to one or more objects."""

    def __init__(self, hand, assets, contact_sets, device=None, config: AdaptConfig | None = None):
        if len(assets) != len(contact_sets) or not assets:
            raise CordexError("adapt", "need one contact set per object")
        self.hand, self.assets, self.contact_sets = hand, list(assets), list(contact_sets)
        self.cfg = config or AdaptConfig()
        self.device = wp.get_device(device)
        self.weights = {**DEFAULT_WEIGHTS, **self.cfg.weights}  # AdaptConfig checked the names
        self.hand_arrays = HandArrays.from_model(hand, self.device)
        self.objects = ObjectBatch.from_assets(self.assets, self.device, self.cfg.num_samples, self.cfg.seed)
        pos, nrm, cdf, count, cs, ci = _candidate_tables(hand, self.contact_sets, [a.name for a in self.assets], self.cfg.contact_segments)
        self.cand_host = (pos, nrm, cdf, count)
        designated = np.zeros(pos.shape[:2], bool)  # (O, F)
        for o, a in enumerate(self.assets):
            designated[o, [hand.fingers.index(f) for f in a.designated_fingers if f in hand.fingers]] = True
        # (O, F) prior weight per object and finger: the designated fingers' counts more than the other fingers' with
        # targets; where no other finger has a target (contacts from the regions, a pinch) there is nothing to outweigh
        others = ((count > 0) & ~designated).any(1, keepdims=True)
        self.cand_weight = np.where(designated & others, self.cfg.designated_weight, 1.0)
        # (O, F) m^2: the robust scale of each finger's prior (0: quadratic; the designated fingers' always)
        self.cand_scale = np.where(designated, 0.0, 0.0 if self.cfg.prior_scale is None else self.cfg.prior_scale ** 2)
        self.model = EnergyModel.build(hand, self.hand_arrays, self.objects, pos, nrm, self.weights, self.cfg.alpha, self.cand_weight,
                                       self.cfg.fc_palm, self.cfg.fc_length, self.cfg.pregrasp_fraction, cs, ci, self.cand_scale,
                                       self.cfg.squeeze_contact, self.cfg.squeeze_floor)
        dev = self.device
        self.obj_cdf = wp.array(cdf.astype(np.float32), dtype=float, device=dev)
        self.obj_count = wp.array(count, dtype=wp.int32, device=dev)
        self.cand_start = wp.array(cs, dtype=wp.int32, device=dev)
        self.cand_idx = wp.array(ci, dtype=wp.int32, device=dev)
        self._cand_idx_host, self._cand_start_host = ci, cs

    # ------------------------------------------------------------------ initialisation
    def initial_grasps(self, per_object: int):
        """Host-side initial state (object frame): root pos, quat (wxyz), q, selections.

        Each grasp tries ``init_candidates`` starts. A start picks a pre-shape (the open pose
        closed by a random fraction in ``init_close``) and places the hand so that the fingertip
        pads of the fingers with targets sit on their targets with the pad normals against the
        surface normals: a least-squares rigid fit (Kabsch) of pad points and pad-normal offsets
        to target points and normal offsets when two or more fingers have targets; for one finger
        the pad is aligned and the roll about the normal is random; without targets the palm faces
        the object from a random direction. With two or more targets, the last ``init_palm`` of the
        starts are power grasps where such a place exists: the fit also puts the palm's centre, facing the surface, where the
        object is left by the ray from the centre of the targets of the fingers other than the thumb
        along minus their mean normal (the far side of a handle whose front the fingers hold), with a
        more closed pre-shape (``init_palm_close``). The start of lowest energy (penetration
        included) is kept, lifted ``init_lift`` off the surface.
        """
        h, cfg = self.hand, self.cfg
        rng = np.random.default_rng(cfg.seed)
        pos_c, nrm_c, cdf, count = self.cand_host
        F = len(h.fingers)
        n = per_object * len(self.assets)
        obj = np.repeat(np.arange(len(self.assets)), per_object)
        M = max(1, cfg.init_candidates)
        eye = np.tile([1.0, 0, 0, 0], (8, 1))

        def preshapes(close):  # 8 pre-shapes: the open pose closed by fractions in ``close``; their pads (S, F, 3)
            fr = np.linspace(close[0], close[1], len(eye))
            q = np.clip(h.open_pose + fr[:, None] * h.close_direction * (h.upper - h.lower), h.lower, h.upper)
            return (q, *h.points_numpy(np.zeros((len(eye), 3)), eye, q, "fingertip"))

        qpre, pads, pad_n = preshapes(cfg.init_close)
        palm = h.aux.pos[h.aux.link == 0]
        palm_c = palm.mean(0) if len(palm) else np.zeros(3)
        # candidate resolved by each finger: a random hand point of its links, a confidence-weighted object candidate
        cs, ci = self._cand_start_host, self._cand_idx_host
        hand_sel = np.stack([ci[rng.integers(cs[f], cs[f + 1], n)] for f in range(F)], 1).astype(np.int32)
        obj_sel = -np.ones((n, F), np.int32)
        u = rng.random((n, F))
        for f in range(F):
            k_f = count[obj, f]
            has = k_f > 0
            below = (cdf[obj, f] < u[:, f : f + 1]) & (np.arange(cdf.shape[2]) < k_f[:, None])
            obj_sel[has, f] = np.minimum(below.sum(1), k_f - 1)[has]
        cand_k = rng.integers(len(eye), size=(n, M))
        roll = rng.uniform(0, 2 * np.pi, (n, M))
        u_dir = rng.normal(size=(n, M, 3))
        u_dir /= np.linalg.norm(u_dir, axis=-1, keepdims=True)
        R = np.zeros((n, M, 3, 3))
        t = np.zeros((n, M, 3))
        lift = np.zeros((n, M, 3))
        # power-grasp starts: the last mp of each grasp's starts, their pre-shapes, the palm's centre and normal
        mp = int(np.floor(cfg.init_palm * M + 0.5))
        qpalm, ppads, ppad_n = preshapes(cfg.init_palm_close)
        aux_p, aux_n = h.points_numpy(np.zeros((1, 3)), eye[:1], h.open_pose[None], "aux")
        on_palm = h.aux.link == 0
        palm_n = aux_n[0][on_palm].sum(0)
        if np.linalg.norm(palm_n) < 1e-6:  # a hand without palm points (with normals): no power-grasp starts
            mp = 0
        else:
            palm_p, palm_n = aux_p[0][on_palm].mean(0), palm_n / np.linalg.norm(palm_n)
        power = np.zeros((n, M), bool)
        others = np.array([f != "thumb" for f in h.fingers])
        for o in range(len(self.assets)):  # one placement rule per object (its fingers with targets)
            rows = np.nonzero(obj == o)[0]
            tf = np.nonzero(count[o] > 0)[0]
            k = cand_k[rows]  # (g, M)
            tgt = pos_c[o, tf[None, :], obj_sel[rows][:, tf]]  # (g, T, 3)
            tn = nrm_c[o, tf[None, :], obj_sel[rows][:, tf]]
            if len(tf) >= 2:  # Kabsch of the pads (and pad-normal offsets) onto the targets (and normal offsets)
                src = np.concatenate([pads[k][:, :, tf], pads[k][:, :, tf] + cfg.init_offset * pad_n[k][:, :, tf]], 2)
                dst = np.concatenate([tgt, tgt - cfg.init_offset * tn], 1)[:, None]
                Rg, tg = _kabsch(src, np.broadcast_to(dst, src.shape))
                ln = np.broadcast_to(tn.mean(1)[:, None], (len(rows), M, 3))
                nt = others[tf]
                P, N = far_side(self.objects, o, tgt[:, nt].mean(1), tn[:, nt].mean(1)) if mp and nt.any() else (None, None)
                # not where a finger's target is (a pinch across the object: the thumb's own target is there)
                clear = np.linalg.norm(tgt - P[:, None], axis=-1).min(1) > PALM_CLEARANCE if P is not None else []
                g = np.nonzero(clear)[0]
                if len(g):
                    kk = k[g, M - mp:]
                    src = np.concatenate([ppads[kk][:, :, tf], ppads[kk][:, :, tf] + cfg.init_offset * ppad_n[kk][:, :, tf],
                                          np.broadcast_to(palm_p, kk.shape + (1, 3)),
                                          np.broadcast_to(palm_p + cfg.init_offset * palm_n, kk.shape + (1, 3))], 2)
                    dst = np.concatenate([tgt[g], tgt[g] - cfg.init_offset * tn[g], P[g, None],
                                          (P - cfg.init_offset * N)[g, None]], 1)[:, None]
                    Rg, tg = Rg.copy(), tg.copy()
                    Rg[g, M - mp:], tg[g, M - mp:] = _kabsch(src, np.broadcast_to(dst, src.shape))
                    power[rows[g], M - mp:] = True
            elif len(tf) == 1:  # the pad against the target normal, a random roll about it
                n0 = np.broadcast_to(tn[:, None, 0], (len(rows), M, 3))
                Rg = quat_to_mat(axis_angle_quat(n0, roll[rows])) @ quat_to_mat(rotation_between(pad_n[k][:, :, tf[0]], -n0))
                tg = tgt[:, None, 0] - np.einsum("gmij,gmj->gmi", Rg, pads[k][:, :, tf[0]])
                ln = n0
            else:  # no targets: the palm faces the object from a random direction
                ud = u_dir[rows]
                Rg = quat_to_mat(axis_angle_quat(ud, roll[rows])) @ _frame_with_y(ud)
                ext = (ud @ self.assets[o].vertices.T).max(-1)
                tg = ud * (ext[..., None] + 0.01) - np.einsum("gmij,j->gmi", Rg, palm_c)
                ln = ud
            R[rows], t[rows] = Rg, tg
            norm = np.linalg.norm(ln, axis=-1, keepdims=True)
            lift[rows] = np.where(norm > 1e-6, ln / np.maximum(norm, 1e-12), 0.0)
        cand_p = t + cfg.init_lift * lift
        cand_q = mat_to_quat(R)
        qc = np.where(power[..., None], qpalm[cand_k], qpre[cand_k])  # (n, M, dof)
        qc = np.clip(qc + rng.normal(0, cfg.joint_jitter, qc.shape), h.lower, h.upper)
        b = self._lowest_energy(obj, cand_p, cand_q, qc, hand_sel, obj_sel)
        r = np.arange(n)
        return obj, cand_p[r, b], cand_q[r, b], qc[r, b], hand_sel, obj_sel

    def _lowest_energy(self, obj, cand_p, cand_q, q, hand_sel, obj_sel) -> np.ndarray:
        n, keep = cand_p.shape[:2]
        if keep == 1:
            return np.zeros(n, np.int64)
        rep = lambda x: np.repeat(x, keep, axis=0)  # noqa: E731
        d = energy_data(self.model, rep(obj), cand_p.reshape(-1, 3), cand_q.reshape(-1, 4), q.reshape(-1, q.shape[-1]),
                        rep(hand_sel), rep(obj_sel), requires_grad=False)
        grasp_energy(self.model, d)
        e = d.total.numpy().reshape(n, keep)
        return np.argmin(np.where(np.isfinite(e), e, np.inf), axis=1)

    # ------------------------------------------------------------------ optimisation
    def run(self, per_object: int, iterations: int | None = None, capture: bool | None = None) -> dict:
        """Optimise ``per_object`` grasps on every object; returns host arrays (see :func:`grasps.GraspSet`).

        With ``oversample`` k > 1, k x ``per_object`` grasps are optimised in the same launch and
        ``per_object`` are kept for each object: first those that pass :func:`grasp_checks` (every
        finger with a target touching, no interpenetration, joints in limits), then those whose
        pre-grasp (:meth:`pregrasp_penetration`) stays clear of the object, then (with ``select_touch``)
        those whose thumb touches, then those with the most fingers touching, then by final energy.
        The energy alone is a poor judge of that: a grasp with a finger resting off its target can
        have lower energy than one pressing on it. Costs k times the optimisation."""
        cfg = self.cfg
        if iterations is not None:
            cfg.iterations = int(iterations)
        k = max(1, int(cfg.oversample))
        if k > 1:
            res = self._optimise(per_object * k, capture)
            failed = ~grasp_checks(res, cfg.select_contact, cfg.select_penetration)
            # then, among those, a pre-grasp inside the object (it throws the object when the hand opens)
            open_bad = np.zeros(len(failed), bool) if cfg.select_open_penetration is None else \
                ~(res["open_penetration"] < cfg.select_open_penetration)
            # then the thumb off the object, then the number of fingers off it (the thumb opposes the others)
            off = np.zeros(res["finger_contact"].shape, bool) if cfg.select_touch is None else \
                ~(res["finger_contact"] < cfg.select_touch)
            thumb_off = off[:, self.hand.fingers.index("thumb")] if "thumb" in self.hand.fingers else np.zeros(len(off), bool)
            keys = (res["energy"], off.sum(1), thumb_off, open_bad, failed)  # np.lexsort: the last key first
            keep = np.concatenate([o_idx[np.lexsort([k[o_idx] for k in keys])[:per_object]]
                                   for o_idx in (np.nonzero(res["object_index"] == o)[0] for o in range(len(self.assets)))])
            return {key: v[keep] for key, v in res.items()}
        return self._optimise(per_object, capture)

    def _optimise(self, per_object: int, capture: bool | None) -> dict:
        cfg = self.cfg
        self.timings = {}
        t_init = time.perf_counter()
        obj, rp, rq, q, hs, osel = self.initial_grasps(per_object)
        self.timings["init_s"] = time.perf_counter() - t_init
        n = len(obj)
        dev, m = self.device, self.model
        d = energy_data(m, obj, rp, rq, q, hs, osel)
        old = EnergyData.zeros(m, n, requires_grad=False)
        g_old = (wp.zeros_like(d.fk.root_pos), wp.zeros_like(d.fk.root_quat), wp.zeros_like(d.fk.q))
        ema = (wp.zeros_like(d.fk.root_pos), wp.zeros_like(d.fk.root_quat), wp.zeros_like(d.fk.q))
        it = wp.zeros(1, dtype=wp.int32, device=dev)
        accepted = wp.zeros(n, dtype=wp.int32, device=dev)
        ones = wp.ones(n, dtype=float, device=dev)
        tape = wp.Tape()

        def energy_and_grad():
            energy_and_gradient(m, d, tape, ones)

        sched = (cfg.step_size, cfg.step_decay, cfg.step_every, cfg.ema)

        def iteration():
            for a, b in ((d.fk.root_pos, old.fk.root_pos), (d.fk.root_quat, old.fk.root_quat), (d.fk.q, old.fk.q),
                         (d.hand_sel, old.hand_sel), (d.obj_sel, old.obj_sel), (d.total, old.total)):
                wp.copy(b, a)
            for a, b in zip((d.fk.root_pos.grad, d.fk.root_quat.grad, d.fk.q.grad), g_old):
                wp.copy(b, a)
            wp.launch(_step_vec3, dim=n, inputs=[*sched, it, d.fk.root_pos, g_old[0], ema[0]], device=dev)
            wp.launch(_step_quat, dim=n, inputs=[*sched, it, d.fk.root_quat, g_old[1], ema[1]], device=dev)
            wp.launch(_step_q, dim=(n, self.hand.dof), inputs=[*sched, it, m.lower, m.upper, d.fk.q, g_old[2], ema[2]], device=dev)
            switch_until = max(1, int(cfg.switch_until * cfg.iterations))
            wp.launch(_resample, dim=(n, m.num_fingers), inputs=[cfg.seed, cfg.switch_prob, switch_until, self.cand_start, self.cand_idx,
                                                                 self.obj_cdf, self.obj_count, it, d.grasp_object],
                      outputs=[d.hand_sel, d.obj_sel], device=dev)
            energy_and_grad()
            wp.launch(_accept, dim=n, inputs=[cfg.seed, cfg.temperature, cfg.temp_decay, cfg.temp_every, it, old.total,
                                              old.fk.root_pos, old.fk.root_quat, old.fk.q, *g_old, old.hand_sel, old.obj_sel,
                                              d.total, d.fk.root_pos, d.fk.root_quat, d.fk.q, d.fk.root_pos.grad,
                                              d.fk.root_quat.grad, d.fk.q.grad, d.hand_sel, d.obj_sel, accepted], device=dev)
            wp.launch(_tick, dim=1, inputs=[it], device=dev)

        energy_and_grad()
        e0 = d.total.numpy().copy()
        t_opt = time.perf_counter()
        use_graph = self.device.is_cuda if capture is None else capture
        _repeat(iteration, cfg.iterations, use_graph, dev)
        wp.synchronize_device(dev)
        self.timings["loop_s"] = time.perf_counter() - t_opt
        if cfg.close_gap is not None and cfg.close_steps > 0:
            t_close = time.perf_counter()
            self._close_fingers(d, use_graph)
            wp.synchronize_device(dev)
            self.timings["close_s"] = time.perf_counter() - t_close
        # final energy terms at the accepted state
        grasp_energy(m, d)
        full_joint_q(m.hand, d.fk)
        wp.synchronize_device(dev)
        self.timings["optimise_s"] = time.perf_counter() - t_opt  # iterations, closing, final energy
        out = self._results(d, obj, e0, accepted.numpy())
        out["open_penetration"] = self.pregrasp_penetration(out)
        return out

    def pregrasp_penetration(self, res: dict, fraction: float | None = None) -> np.ndarray:
        """(N,) metres: the interpenetration (both ways) of each grasp of ``res`` with its closing joints
        opened ``fraction`` (default ``pregrasp_fraction``) of the way towards the open pose, where
        the verifier starts closing from (``verify.open_fraction``): a finger whose back enters the
        object as it opens throws the object at the start of the simulation."""
        h = self.hand
        f = self.cfg.pregrasp_fraction if fraction is None else fraction
        q = res["q"]
        closing = h.squeeze_joints.astype(np.float64)
        q_open = h.open_pose[None] * closing + q * (1.0 - closing)
        qs = np.clip(q + f * (q_open - q), h.lower, h.upper)
        d = energy_data(self.model, res["object_index"], res["root_pos"], res["root_quat"], qs, res["hand_point"],
                        np.maximum(res["object_candidate"], -1), requires_grad=False)
        forward_kinematics(self.model.hand, d.fk)
        met = grasp_metrics(self.model, d, self.cand_start, self.cand_idx)
        return met["penetration"].numpy().astype(np.float64)

    def _closing_tables(self) -> dict:
        """Which actuators move each geom (its link or an ancestor driven by them), the closing
        direction, and each actuator's lever bound (see :func:`closing_levers`)."""
        from .kernels.losses import geom_arrays

        h, dev = self.hand, self.device
        moves = _geom_moved_by(h)
        arr = lambda x, t: wp.array(x, dtype=t, device=dev)  # noqa: E731
        geoms = dict(geom_arrays(h.geoms, dev), moved_by=arr(moves, wp.int32))
        return {"geoms": geoms, "close_direction": arr(h.close_direction.astype(np.float32), float),
                "lever": arr(closing_levers(h).astype(np.float32), float), "lower": self.model.lower, "upper": self.model.upper}

    def _close_fingers(self, d: EnergyData, use_graph: bool = False):
        """Close the hand: every closing actuator advances along its closing direction until something
        it moves is within ``close_gap`` of the object (or it reaches its limit); one whose links
        are inside the object backs off the same way until they are clear, unless backing off takes
        them deeper (the object behind the finger: then it stays where it was).

        Conservative advancement: each step an actuator moves by its clearance over the gap divided by
        a bound on how fast the primitives it moves approach anything (its lever, which counts the
        other actuators moving the same primitives), so no step overshoots the gap; at least
        ``close_step``. Converges in tens of steps instead of sweeping the range at a fixed step.
        The optimiser leaves fingers a few millimetres off the surface (the penetration term keeps
        them clear); a grasp needs them touching. Leaves ``d.fk.q`` updated; the caller's
        :func:`grasp_energy` recomputes the link poses.
        """
        from .kernels.proximity import actuator_clearance, advance_fingers

        cfg = self.cfg
        if not hasattr(self, "_close_tables"):
            self._close_tables = self._closing_tables()
        t = self._close_tables
        shape = (d.fk.num_grasps, self.hand.dof)
        dist = wp.empty(shape, dtype=float, device=self.device)
        backed, backed_from = wp.zeros(shape, dtype=float, device=self.device), wp.zeros(shape, dtype=float, device=self.device)
        frozen = wp.zeros(shape, dtype=wp.int32, device=self.device)

        def step():
            forward_kinematics(self.model.hand, d.fk)
            actuator_clearance(self.objects.mesh_ids, t["geoms"], d.grasp_object, d.fk.link_pose, dist)
            advance_fingers(t, dist, cfg.close_step, cfg.close_gap, d.fk.q, backed, backed_from, frozen)

        _repeat(step, cfg.close_steps, use_graph, self.device)

    # ------------------------------------------------------------------ metrics
    def _results(self, d: EnergyData, obj, e0, accepted) -> dict:
        h = self.hand
        t = time.perf_counter()
        met = grasp_metrics(self.model, d, self.cand_start, self.cand_idx)
        pen, surface, target, touch = (met[k].numpy().astype(np.float64) for k in ("penetration", "surface", "target", "contact"))
        self.timings["metrics_s"] = time.perf_counter() - t
        osel = d.obj_sel.numpy()
        surface[surface < 0] = np.nan
        has = osel >= 0
        contact = np.where(has, touch, np.nan)  # where the finger touches: its closest contact candidate
        target = np.where(has, target, np.nan)
        q = d.fk.q.numpy()
        return {
            "root_pos": d.fk.root_pos.numpy().astype(np.float64), "root_quat": xyzw_to_wxyz(d.fk.root_quat.numpy()).astype(np.float64),
            "q": q.astype(np.float64), "q_full": d.fk.q_full.numpy().astype(np.float64), "object_index": obj.astype(np.int32),
            "hand_point": d.hand_sel.numpy().astype(np.int32), "object_candidate": osel.astype(np.int32),
            "terms": d.terms.numpy().astype(np.float64), "energy": d.total.numpy().astype(np.float64),
            "energy_initial": e0.astype(np.float64), "contact_distance": contact, "target_distance": target,
            "surface_distance": surface, "penetration": pen, "accepted_steps": accepted.astype(np.int32),
            "finger_contact": touch,  # (N, F) every finger's closest contact candidate to the surface, targets or not
            "joint_violation": np.maximum(np.maximum(q - h.upper, h.lower - q), 0).max(1),
        }


def grasp_checks(res: dict, contact: float = 0.002, penetration: float = 0.001) -> np.ndarray:
    """(N,) bool per grasp of an :meth:`Adapter.run` result: every finger with a target has a contact
    candidate within ``contact`` of the surface, the interpenetration (both ways) is below
    ``penetration`` and the joints are within their limits."""
    cd = np.where(np.isnan(res["contact_distance"]), 0.0, res["contact_distance"]).max(axis=1)
    return (cd < contact) & (res["penetration"] < penetration) & (res["joint_violation"] <= 1e-6)


def _repeat(fn, times: int, use_graph: bool, device):
    """Run ``fn`` ``times`` times; on a CUDA device the first run warms up (module loads) and the rest
    replay one captured CUDA graph (a capture records the launches without running them)."""
    if times < 1:
        return
    fn()
    if use_graph and times > 1:
        with wp.ScopedCapture(device=device) as cap:
            fn()
        for _ in range(times - 1):
            wp.capture_launch(cap.graph)
    else:
        for _ in range(times - 1):
            fn()


def _geom_moved_by(h) -> np.ndarray:
    """(geom, actuator) 1 where the actuator drives the geom's link or one of its ancestors."""
    moves = np.zeros((h.num_links, h.dof), np.int32)
    for link in range(1, h.num_links):
        moves[link] = moves[h.link_parent[link]]
        j = h.link_joint[link]
        if j >= 0:
            moves[link, h.joint_src[j]] = 1
    return moves[[g.link for g in h.geoms]]


def geom_core_points(h) -> np.ndarray:
    """(geom, CORE_POINTS, 3) the core points of each primitive in its link frame, in the order of
    :func:`cordex_warp.kernels.proximity.primitive_core_point` (its NumPy twin)."""
    from .kernels.proximity import CORE_POINTS

    out = np.zeros((len(h.geoms), CORE_POINTS, 3))
    for g, geom in enumerate(h.geoms):
        size = np.array(list(geom.size) + [0.0] * (3 - len(geom.size)))
        if geom.kind in ("capsule", "cylinder"):
            local = np.zeros((CORE_POINTS, 3))
            local[:, 2] = np.linspace(-size[1], size[1], CORE_POINTS)
        elif geom.kind == "box":
            k = np.arange(8)
            corners = np.stack([1 - 2 * (k % 2), 1 - 2 * ((k // 2) % 2), 1 - 2 * (k // 4)], 1) * size
            faces = np.stack([sign * size[a] * np.eye(3)[a] for a in range(3) for sign in (1.0, -1.0)])  # +x, -x, +y, ...
            local = np.concatenate([corners, faces])[:CORE_POINTS]
        else:
            local = np.zeros((CORE_POINTS, 3))
        out[g] = local @ quat_to_mat(geom.pose.q).T + geom.pose.p
    return out


def closing_levers(h, samples: int = 64, seed: int = 0, eps: float = 1e-4, safety: float = 1.2) -> np.ndarray:
    """Per actuator, a bound (m/rad) on how fast the core points of what it moves approach anything
    when all closing actuators step together: ``max over its geoms g of sum over the closing
    actuators a' moving g of L[a', g]``, with ``L[a', g]`` the largest core-point speed of g per unit
    of actuator a' over sampled joint configurations (finite differences), times ``safety``.
    Non-closing actuators get 1 (unused)."""
    rng = np.random.default_rng(seed)
    q = np.concatenate([h.open_pose[None], h.upper[None], h.lower[None],
                        rng.uniform(h.lower, h.upper, (samples, h.dof))])
    pts = geom_core_points(h)
    link = np.array([g.link for g in h.geoms])
    root = (np.zeros((len(q), 3)), np.tile([1.0, 0, 0, 0], (len(q), 1)))

    def world(qq):
        R, P = h.fk_numpy(*root, qq)
        return np.einsum("ngij,gkj->ngki", R[:, link], pts) + P[:, link][:, :, None]

    x0 = world(q)
    closing = np.nonzero(h.close_direction)[0]
    moved = _geom_moved_by(h)
    L = np.zeros((h.dof, len(h.geoms)))
    for a in closing:
        dq = np.zeros(h.dof)
        dq[a] = eps * np.sign(h.close_direction[a])
        x1 = world(q + dq)
        L[a] = np.linalg.norm(x1 - x0, axis=-1).max(axis=(0, 2)) / eps * abs(h.close_direction[a])
    lever = np.ones(h.dof)
    for a in closing:
        gs = np.nonzero(moved[:, a])[0]
        if len(gs):
            lever[a] = safety * max(L[closing][:, g][moved[g, closing] > 0].sum() for g in gs)
    return np.maximum(lever, 1e-3)


def far_side(objects, o: int, origin: np.ndarray, normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, where the ray from ``origin`` (a point on the surface of object ``o`` of the batch
    ``objects``, 1 cm out along ``normal``) along minus ``normal`` leaves the object after entering it:
    (N, 3) points and outward face normals, NaN where it does not pass through (fewer than two
    crossings). One Warp ray query pair per row on the batch's device."""
    from .kernels.raycast import exit_points

    d = -normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
    start = origin - 0.01 * d
    n, dev = len(start), objects.device
    if n == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    point, nrm = wp.zeros(n, dtype=wp.vec3, device=dev), wp.zeros(n, dtype=wp.vec3, device=dev)
    found = wp.zeros(n, dtype=wp.int32, device=dev)
    exit_points(objects.mesh_ids, wp.full(n, int(o), dtype=wp.int32, device=dev),
                wp.array(start.astype(np.float32), dtype=wp.vec3, device=dev),
                wp.array(d.astype(np.float32), dtype=wp.vec3, device=dev), point, nrm, found)
    ok = found.numpy().astype(bool)[:, None]
    return (np.where(ok, point.numpy().astype(np.float64), np.nan),
            np.where(ok, nrm.numpy().astype(np.float64), np.nan))


def _kabsch(src: np.ndarray, dst: np.ndarray):
    """Rotations R and translations t minimising sum |R src + t - dst|^2 (proper rotations), batched
    over leading dimensions: src, dst (..., P, 3) -> R (..., 3, 3), t (..., 3)."""
    cs, cd = src.mean(-2, keepdims=True), dst.mean(-2, keepdims=True)
    H = np.swapaxes(src - cs, -1, -2) @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    V, Ut = np.swapaxes(Vt, -1, -2), np.swapaxes(U, -1, -2)
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = np.sign(np.linalg.det(V @ Ut))
    R = V @ D @ Ut
    return R, cd[..., 0, :] - np.einsum("...ij,...j->...i", R, cs[..., 0, :])


def _frame_with_y(u):
    """Rotations (..., 3, 3) whose +y axis is ``u`` (..., 3) (so the palm normal, -y, faces -u)."""
    y = u / np.linalg.norm(u, axis=-1, keepdims=True)
    helper = np.where((np.abs(y[..., 2]) < 0.9)[..., None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    z = helper - np.sum(helper * y, -1, keepdims=True) * y
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    return np.stack([np.cross(y, z), y, z], axis=-1)



# ----------------------------------------------------------------------------------- the stage
def check_missing(cs, where: str, cfg: AdaptConfig, asset):
    """Refuse a contact set whose transfer left a designated finger of the object without candidates,
    unless ``allow_missing``. Other fingers without candidates just get no target (as contacts from
    the labelled regions give none)."""
    missing = [f for f in (cs.meta or {}).get("missing") or [] if f in asset.designated_fingers]
    if missing and not cfg.allow_missing:
        raise CordexError(where, f"the transfer found no contact for the designated finger(s) {', '.join(missing)} on this "
                                 f"object; --allow-missing goes on without {'it' if len(missing) == 1 else 'them'}")


def _worst_finger(x: np.ndarray) -> np.ndarray:
    """(N,) the largest entry per row of (N, F), ignoring NaN (NaN where a row is all NaN)."""
    out = np.where(np.isnan(x), -np.inf, x).max(axis=1) if x.size else np.full(len(x), np.nan)
    return np.where(np.isfinite(out), out, np.nan)


def grasp_summary(gs, hand) -> dict:
    """Medians of a grasp set: where the fingers with targets touch (contact distance: their
    closest contact candidate to the surface) and how far they end from their targets, the
    interpenetration, the energy; and the share that touch without interpenetrating (< 2 mm,
    < 1 mm: :func:`grasp_checks` without the joint limits)."""
    a = gs.arrays
    cd, td = _worst_finger(a["contact_distance"]) * 1000, _worst_finger(a["target_distance"]) * 1000
    pen = a["penetration"] * 1000
    q = a["q"]
    viol = np.maximum(np.maximum(q - hand.upper, hand.lower - q), 0).max(1) if len(q) else np.zeros(0)

    def med(x):
        return float(np.nanmedian(x)) if len(x) and np.isfinite(x).any() else None

    return {"grasps": int(len(q)), "contact_distance_mm": med(cd), "target_distance_mm": med(td), "penetration_mm": med(pen),
            "energy": med(a["energy"]), "energy_initial": med(a["energy_initial"]),
            "within_2mm_and_1mm": float(np.mean((np.nan_to_num(cd, nan=0.0) < 2.0) & (pen < 1.0))) if len(q) else 0.0,
            "joints_within_limits": bool(np.all(viol <= 1e-6))}


def adapt_shard(ctx, shard, settings) -> dict:
    """Shard function of the Adapt stage: one hand, a group of objects in one launch.

    ``args``: ``hand`` (built-in name) or ``hand_file`` (a cordex hand USD, relative), ``objects``
    (``id``, ``object``, ``contacts``: relative paths), and ``outputs`` (one grasp set per object) or
    ``output`` (one grasp set of the group)."""
    from .config import from_dict
    from .contacts import ContactSet
    from .grasps import GraspSet
    from .hands import load_hand
    from .npz_io import sha256_file
    from .scenes.object_usd import read_object_usd
    from .warp_setup import init_warp

    a = shard.args
    cfg = from_dict(AdaptConfig, settings["adapt"], "adapt settings")
    device = init_warp(ctx.device)
    hand = load_hand(a["hand"]) if a.get("hand") else load_hand(ctx.path(a["hand_file"]))
    obj_paths = [ctx.path(o["object"]) for o in a["objects"]]
    con_paths = [ctx.path(o["contacts"]) for o in a["objects"]]
    assets = [read_object_usd(p) for p in obj_paths]
    sets = []
    for o, asset, cp in zip(a["objects"], assets, con_paths):
        if asset.name != o["id"]:
            raise CordexError(obj_paths[len(sets)], f"holds object '{asset.name}', not '{o['id']}'")
        cs = ContactSet.load(cp)
        cs.check_object(asset.name, cp).validate(cp, asset)
        check_missing(cs, cp, cfg, asset)
        sets.append(cs)
    t0 = time.perf_counter()
    ad = Adapter(hand, assets, sets, device, cfg)
    res = ad.run(cfg.num)
    seconds = time.perf_counter() - t0
    # where the hand came from (the user's file; the shard's own copy is a snapshot of it)
    meta = {"hand": hand.name, "hand_source": "builtin" if a.get("hand") else ctx.path(a.get("hand_source") or a["hand_file"]),
            "actuated": list(hand.actuated), "joints": hand.joint_names, "fingers": list(hand.fingers), "terms": list(TERMS),
            "hand_point_links": [hand.links[i].name for i in hand.points.link],
            "objects": [{"id": o["id"], "name": asset.name, "path": p, "sha256": sha256_file(p)}
                        for o, asset, p in zip(a["objects"], assets, obj_paths)],
            "contacts": con_paths, "config": settings["adapt"], "weights": ad.weights, "device": str(device)}
    gs = GraspSet(meta, {k: res[k] for k in res if k in GRASP_ARRAYS})
    if "outputs" in a:
        for o, rel in zip(a["objects"], a["outputs"]):
            gs.select(gs.of_object(o["id"])).save(ctx.path(rel))
    else:
        gs.save(ctx.path(a["output"]))
    per_object = {o["id"]: grasp_summary(gs.select(gs.of_object(o["id"])), hand) for o in a["objects"]}
    return {"hand": hand.name, "seconds": round(seconds, 3), "grasps": len(gs), "objects": per_object}


def adapt_job(cfg: AdaptConfig, hand: str | None, hand_file: str | None, objects: list[dict], out_of=None,
              output_of=None, hand_source: str | None = None) -> "StageJob":  # noqa: F821
    """The Adapt stage's job: ``objects`` (``id``, ``object``, ``contacts``, relative to the root) in
    groups of ``cfg.objects_per_shard``, in the given order; each shard writes ``out_of(id)`` per
    object, or ``output_of(group index)`` for the group."""
    from .config import to_dict
    from .jobs import Shard, StageJob

    name = hand or os.path.splitext(os.path.basename(hand_file))[0]
    shards = []
    step = cfg.objects_per_shard
    for g in range(0, len(objects), step):
        group = objects[g:g + step]
        args = {"hand": hand, "hand_file": hand_file, "hand_source": hand_source, "objects": group}
        if out_of is not None:
            args["outputs"] = [out_of(o["id"]) for o in group]
        else:
            args["output"] = output_of(g // step)
        inputs = [o["object"] for o in group] + [o["contacts"] for o in group] + ([hand_file] if hand_file else [])
        shards.append(Shard(key=f"{name}/{g // step:05d}", args=args, inputs=tuple(inputs),
                            outputs=tuple(args["outputs"] if out_of is not None else [args["output"]]),
                            size=len(group) * cfg.num, gpu=1.0))
    return StageJob(name="adapt", settings={"adapt": to_dict(cfg)}, shards=tuple(shards), fn=adapt_shard, unit="grasps",
                    # a run made before a setting existed did the work as this value does (the power starts: none)
                    defaults={"adapt": {**to_dict(AdaptConfig()), "init_palm": 0.0}})


def adapt_files(hand_name: str, object_paths: list[str], contact_paths: list[str], num: int | None, out: str,
                device=None, config: AdaptConfig | None = None, annotations: str | None = None, executor=None,
                progress=None, restart: bool = False) -> dict:
    """Read a hand, objects (USD) and contact files, adapt ``num`` grasps per object, write ``out``.

    Resumable: the groups of ``objects_per_shard`` objects finished wait in ``<out>.parts/`` and a
    killed run picks up there; the grasp set appears, whole, at the end."""
    import dataclasses
    import shutil

    from .grasps import GraspSet
    from .hands import BUILTIN, export_hand, load_hand
    from .jobs import Ledger, removed_if_nothing_done, run_stage
    from .warp_setup import init_warp

    cfg = config or AdaptConfig()
    if num is not None:
        if num < 1:
            raise CordexError(f"--num {num}", "must be >= 1")
        cfg = dataclasses.replace(cfg, num=int(num))
    if len(contact_paths) != len(object_paths):
        raise CordexError("--contacts", f"give one contacts file per object ({len(object_paths)} objects, {len(contact_paths)} contacts)")
    if not out.endswith(".npz"):
        raise CordexError(out, "the grasp set is written as .npz")
    if os.path.isdir(out):
        raise CordexError(out, "is a folder; the grasp set is a file")
    for p in list(object_paths) + list(contact_paths):
        if not os.path.isfile(p):
            raise CordexError(p, "no such file")
    device = init_warp(device)
    hand = load_hand(hand_name, annotations)
    from .contacts import ContactSet
    from .scenes.object_usd import read_object_usd

    assets = [read_object_usd(p) for p in object_paths]
    ids = [a.name for a in assets]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise CordexError("--object", f"object '{dup[0]}' is given twice")
    for a, cp in zip(assets, contact_paths):  # every input checked before any work (the shard checks them again)
        cs = ContactSet.load(cp)
        cs.check_object(a.name, cp).validate(cp, a)
        bad = [f for f in cs.fingers if f not in hand.fingers]
        if bad:
            raise CordexError(cp, f"finger '{bad[0]}' is not a finger of hand '{hand.name}' ({', '.join(hand.fingers)})")
        check_missing(cs, cp, cfg, a)
    parts = out + ".parts"
    led = Ledger.read(parts, "job.json", "cordex-adapt-job", 1, "adaptation job")
    t0 = time.time()
    with removed_if_nothing_done(led), led.lock():
        if restart:
            led.forget("adapt")
        hand_file = None
        if hand_name not in BUILTIN:  # the hand as this call loaded it: a changed hand file changes this input
            hand_file = f"{hand.name}.usda"
            export_hand(hand, "usd", os.path.join(parts, hand_file))
        objects = [{"id": i, "object": os.path.relpath(os.path.abspath(p), led.root),
                    "contacts": os.path.relpath(os.path.abspath(c), led.root)} for i, p, c in zip(ids, object_paths, contact_paths)]
        job = adapt_job(cfg, hand.name if hand_name in BUILTIN else None, hand_file, objects,
                        output_of=lambda g: os.path.join("shards", f"group_{g:05d}.npz"),
                        hand_source=None if hand_name in BUILTIN else os.path.relpath(os.path.abspath(hand_name), led.root))
        res = run_stage(led, job, executor, device, progress, redo_hint="rerun with --restart")
        merged = GraspSet.concat([GraspSet.load(os.path.join(parts, s.outputs[0])) for s in job.shards])
        merged.save(out)
        shutil.rmtree(parts, ignore_errors=True)  # while the lock is held: nobody starts there in between
    seconds = time.time() - t0
    s = grasp_summary(merged, hand)
    per_object = [{"object": i, **grasp_summary(merged.select(merged.of_object(i)), hand)} for i in ids]
    return {**s, "out": out, "hand": hand.name, "device": str(device), "iterations": cfg.iterations,
            "seconds": round(seconds, 3), "grasps_per_s": round(len(merged) / max(seconds, 1e-9), 2),
            "optimise_seconds": round(res.seconds, 3), "resumed_groups": res.reused, "objects": per_object}
