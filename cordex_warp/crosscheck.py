"""Cross-check: a sample of verified grasps re-simulated in MuJoCo C, verdicts compared.

The batched verifier (:mod:`cordex_warp.verify`) simulates with MuJoCo Warp and Newton's collision
pipeline. :func:`crosscheck` takes a results file of it, draws a seeded sample of its grasps
(stratified: successes and failures both, in proportion, at least one of each where the results
hold both) and re-simulates each one at a time in MuJoCo C (Newton's ``SolverMuJoCo(use_mujoco_cpu=True)``
with MuJoCo's own convex-convex collision detection: ``VerifyConfig(backend="mujoco_cpu")``) under
the protocol recorded in the results (``meta["protocol"]``: closing, pushes, steps, dt, friction,
PD gains, impratio, thresholds), with only the substeps per step its own (``substeps``; default 8,
a 1.25 ms step: at the protocol's 5 ms MuJoCo C ejects objects from grasps that hold at 1.25 ms,
``benchmarks/NOTES_verify.md``, "The MuJoCo C cross-check"; 0: the protocol's own substeps).

What is compared: ``stable`` (the object's displacement after every push under the protocol's
``max_displacement``, and its rotation where the protocol judges one), as each simulator measured
it; and ``success``, where the reference's success is its own ``stable`` (and not ejected) and the
results' geometric checks: ``functional`` (designated fingers on the functional region after
closing), ``avoid_contact`` and the initial penetration are taken from the results, not re-measured
(they are geometric queries of the same code on the closed pose, not of the contact model). So the
two success verdicts differ exactly where ``stable`` differs on a grasp that passes the geometric
checks. Results made with ``verify.second_opinion`` are compared by the batch's own verdict (a grasp
the second opinion rejected counts as the batch's success).

Returned (and ``cordex crosscheck --json``): the sample (``indices``: grasp indices of the grasp
set), ``stable`` and ``success`` each with ``agree``, ``agreement`` (share of the sample), and the
confusion counts ``both``, ``batched_only``, ``reference_only``, ``neither`` (stable / successful in
both, only in the batched results, only in MuJoCo C, in neither); per disagreement the grasp index,
its object, both verdicts, both displacements (mm, per direction in ``directions`` order) and a
short reason (ejected in one simulator, slid in one direction in one, turned, diverged, or a results
flag that does not match the results' own displacements); ``per_grasp`` rows of the whole sample.

Typical use::

    cordex crosscheck run/verify/inspire/drill_0_000000.npz --sample 16
    python -c "from cordex_warp.crosscheck import crosscheck; print(crosscheck('res.npz', sample=8)['stable'])"
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .config import build, setting, to_dict, validate
from .errors import CordexError

FORMAT, VERSION = "cordex-crosscheck", 1
BATCHED, REFERENCE = "batched", "MuJoCo C"


@dataclass(kw_only=True)
class CrosscheckConfig:
    """The MuJoCo C cross-check of a verification results file (``--set crosscheck.KEY=VALUE``)."""

    SECTION: ClassVar[str] = "crosscheck"
    sample: int = setting(16, min=1, help="grasps re-simulated in MuJoCo C, drawn at random (successes and failures "
                                          "both; all of them if the results hold fewer)")
    seed: int = setting(0, min=0, help="random seed of the sample")
    substeps: int = setting(8, min=0, help="MuJoCo C substeps per protocol step (8: 1.25 ms at the protocol's 10 ms "
                                           "step; 0: the results' own substeps)")
    stratify: bool = setting(True, help="draw successes and failures in proportion, at least one of each where both exist")

    def __post_init__(self):
        validate(self)

    def to_dict(self) -> dict:
        return to_dict(self)


# ----------------------------------------------------------------------------------- inputs
def _grasps_of(results_path: str, meta: dict, grasps_path: str | None) -> str:
    """The grasp set of a results file: ``grasps_path``, else the path its meta records (relative to it)."""
    if grasps_path is None:
        rel = meta.get("grasps")
        if not rel:
            raise CordexError(results_path, "does not record its grasp set: pass the grasp set (--grasps)")
        grasps_path = rel if os.path.isabs(rel) else os.path.join(os.path.dirname(os.path.abspath(results_path)), rel)
        if not os.path.isfile(grasps_path):
            raise CordexError(results_path, f"its grasp set {os.path.normpath(grasps_path)} is missing (pass it with --grasps)")
    elif not os.path.isfile(grasps_path):
        raise CordexError(grasps_path, "no such file")
    return os.path.normpath(grasps_path)


def draw_sample(success: np.ndarray, n: int, seed: int, stratify: bool = True) -> np.ndarray:
    """Row indices (sorted) of a seeded sample of ``n`` of the rows (all if fewer): with ``stratify``,
    successes and failures in proportion, rounded, and at least one of each where both exist and n >= 2."""
    success = np.asarray(success, bool)
    total = len(success)
    n = min(int(n), total)
    rng = np.random.default_rng(int(seed))
    if not stratify or n == total:
        return np.sort(rng.choice(total, n, replace=False))
    ok, bad = np.nonzero(success)[0], np.nonzero(~success)[0]
    k = int(round(n * len(ok) / total))
    if len(ok) and len(bad) and n >= 2:
        k = min(max(k, 1), n - 1)
    k = min(k, len(ok))
    k = max(k, n - len(bad))
    return np.sort(np.concatenate([rng.choice(ok, k, replace=False), rng.choice(bad, n - k, replace=False)]).astype(np.int64))


def _mm(metres) -> list:
    """Millimetres, 2 decimals; None where not finite (a diverged simulation, or a direction not pushed after a
    failed one: verify.early_exit), so the dict is strict JSON."""
    return [round(float(x) * 1000, 2) if np.isfinite(x) else None for x in np.asarray(metres, np.float64)]


def _confusion(batched: np.ndarray, reference: np.ndarray) -> dict:
    b, r = np.asarray(batched, bool), np.asarray(reference, bool)
    n = len(b)
    agree = int(np.sum(b == r))
    return {"agree": agree, "agreement": agree / n if n else None, "both": int(np.sum(b & r)), "batched_only": int(np.sum(b & ~r)),
            "reference_only": int(np.sum(~b & r)), "neither": int(np.sum(~b & ~r))}


def _moved(disp, rot, cfg, bound, pushed=None) -> dict:
    """What a simulator's displacements (m) and rotations (deg) per direction say under the protocol, over the
    directions it pushed (``pushed``, default all: verify.early_exit pushes no more after a failed one)."""
    disp, rot = np.asarray(disp, np.float64), np.asarray(rot, np.float64)
    on = np.ones(disp.shape, bool) if pushed is None else np.asarray(pushed, bool)
    return {"diverged": ~np.isfinite(disp) & on, "ejected": ~(disp <= bound) & on, "slid": ~(disp < cfg.max_displacement) & on,
            "turned": np.zeros(len(disp), bool) if cfg.max_rotation_deg is None else ~(rot < cfg.max_rotation_deg) & on}


def _reason(b: dict, r: dict, cfg, bound) -> str:
    """A short reason for a disagreement on ``stable`` between the batched results ``b`` and MuJoCo C ``r``
    (each: stable, displacement m and rotation deg per direction, optionally the directions pushed; ``b`` may
    name its failure)."""
    from .verify import OVERFLOW_PREFIX

    if str(b.get("failure", "")).startswith(OVERFLOW_PREFIX):
        return f"the batched simulation overflowed a buffer ({b['failure']}): judged unstable whatever it moved"
    dirs = list(cfg.directions)
    mb = _moved(b["displacement"], b["rotation"], cfg, bound, b.get("pushed"))
    mr = _moved(r["displacement"], r["rotation"], cfg, bound, r.get("pushed"))
    b_says = not (mb["slid"].any() or mb["turned"].any())
    if bool(b["stable"]) != b_says:
        return f"the results' stable flag ({bool(b['stable'])}) does not match their own displacements (edited or other results?)"
    loose, held = (mb, mr) if not b["stable"] else (mr, mb)
    who, other = (BATCHED, REFERENCE) if not b["stable"] else (REFERENCE, BATCHED)
    d_loose = np.asarray((b if loose is mb else r)["displacement"], np.float64)
    d_held = np.asarray((b if held is mb else r)["displacement"], np.float64)
    rot_loose = np.asarray((b if loose is mb else r)["rotation"], np.float64)
    for key, what in (("diverged", "diverged (non-finite displacement)"), ("ejected", "ejected the object")):
        if loose[key].any():
            c = int(np.argmax(loose[key]))
            far = "" if key == "diverged" else f" ({d_loose[c]:.2f} m after {dirs[c]}, bound {bound[c]:.2f} m)"
            return f"{who} {what}{far}; {other} held it within {np.nanmax(d_held) * 1000:.1f} mm"
    if loose["slid"].any():
        c = int(np.argmax(loose["slid"]))
        return (f"slid in {who} only: {d_loose[c] * 1000:.1f} mm after {dirs[c]} (limit {cfg.max_displacement * 1000:.0f} mm; "
                f"{other} {d_held[c] * 1000:.1f} mm)")
    if loose["turned"].any():
        c = int(np.argmax(loose["turned"]))
        return f"turned in {who} only: {rot_loose[c]:.1f} deg after {dirs[c]} (limit {cfg.max_rotation_deg:.0f} deg)"
    return "verdicts differ"


# ----------------------------------------------------------------------------------- the reference
def reference_config(protocol, substeps: int = 0) -> list:
    """The MuJoCo C configs of one grasp under ``protocol`` (a ``VerifyConfig``): its every setting, the
    ``mujoco_cpu`` backend and ``substeps`` (0: the protocol's). MuJoCo C simulates one world, so a
    ``parallel`` protocol (each push from the closed grasp) is one ``sequence`` run per direction."""
    from .verify import VerifyMode

    ref = dataclasses.replace(protocol, backend="mujoco_cpu", substeps=int(substeps or protocol.substeps),
                              mode=VerifyMode.SEQUENCE, batch=None, second_opinion=False)
    if protocol.mode == VerifyMode.PARALLEL:
        return [dataclasses.replace(ref, directions=(d,)) for d in protocol.directions]
    return [ref]


def simulate_reference(hand, hand_usd: str, objects, grasp_object, root_pos, root_quat, q, protocol, substeps: int = 0,
                       device=None, log=None, models: dict | None = None) -> dict:
    """Grasps re-simulated one at a time in MuJoCo C (its own contacts) under ``protocol`` with
    ``substeps`` per step (:func:`reference_config`): ``objects`` ``(object_usd, asset)`` pairs,
    ``grasp_object[i]`` the object of grasp ``i``. Returns per grasp ``displacement`` (n, D) m,
    ``rotation`` (n, D) degrees (``protocol.directions`` order; NaN where not pushed), ``pushed`` (n, D),
    ``stable``, ``ejected`` (n,) as the
    protocol judges them, and ``runs_per_grasp``; ``log(i, stable)`` hears each grasp. ``models``, a dict
    the caller keeps, holds the MuJoCo C models built (by object file) for the next call."""
    from .verify import Verifier

    cfgs = reference_config(protocol, substeps)
    grasp_object = np.asarray(grasp_object, np.int64).reshape(-1)
    n, D = len(grasp_object), len(protocol.directions)
    out = {"displacement": np.zeros((n, D)), "rotation": np.zeros((n, D)), "stable": np.zeros(n, bool), "ejected": np.zeros(n, bool),
           "pushed": np.ones((n, D), bool), "runs_per_grasp": len(cfgs)}
    for o in dict.fromkeys(grasp_object.tolist()):  # one model per object (per direction in parallel mode)
        p, asset = objects[o]
        if asset.mass <= 0:
            raise CordexError(p, "object has no mass")
        built = (models or {}).get(p) or [Verifier(hand, hand_usd, p, asset, 1, c, device) for c in cfgs]
        if models is not None:
            models[p] = built
        for j in np.nonzero(grasp_object == o)[0]:
            runs = [m.run(root_pos[j:j + 1], root_quat[j:j + 1], q[j:j + 1]) for m in built]
            out["displacement"][j] = np.concatenate([x["displacement"][0] for x in runs])
            out["rotation"][j] = np.concatenate([x["rotation"][0] for x in runs])
            out["pushed"][j] = np.concatenate([x["pushed"][0] for x in runs])
            out["stable"][j] = all(bool(x["stable"][0]) for x in runs)
            out["ejected"][j] = any(bool(x["ejected"][0]) for x in runs)
            if log is not None:
                log(int(j), bool(out["stable"][j]))
    return out


# ----------------------------------------------------------------------------------- the check
def crosscheck(results_path: str, grasps_path: str | None = None, *, sample: int | None = None, seed: int | None = None,
               substeps: int | None = None, device=None, config: CrosscheckConfig | None = None, hand: str | None = None,
               log=None) -> dict:
    """Re-simulate a seeded sample of the grasps of a verification results file in MuJoCo C and compare
    the verdicts (the module docstring says what and how).

    ``grasps_path``: the results' grasp set (default: the one their meta records); the results must
    be of it (its SHA-256). ``sample``, ``seed``, ``substeps`` override ``config``'s
    (:class:`CrosscheckConfig`); ``hand``: the hand where the grasp set's is not built in;
    ``log(str)`` hears one line per grasp. Bad input raises :class:`CordexError`."""
    from .config import from_dict
    from .grasps import GraspSet
    from .hands import export_hand
    from .scenes.object_usd import read_object_usd
    from .verify import VerifyConfig, VerifyResults, _resolve_hand, check_grasp_objects, ejection_bound
    from .warp_setup import init_warp

    given = {k: v for k, v in (("sample", sample), ("seed", seed), ("substeps", substeps)) if v is not None}
    cfg = build(CrosscheckConfig, given, labels={k: f"crosscheck {k}" for k in given}, base=config)
    if not os.path.isfile(results_path):
        raise CordexError(results_path, "no such file")
    res = VerifyResults.load(results_path)
    meta, arr = res.meta, res.arrays
    if len(res) == 0:
        raise CordexError(results_path, "holds no grasps")
    gpath = _grasps_of(results_path, meta, grasps_path)
    res.check_for(gpath, results_path)
    protocol = from_dict(VerifyConfig, dict(meta.get("protocol") or {}), f"{results_path} protocol")
    gs = GraspSet.load(gpath)
    h, _builtin, hand_file = _resolve_hand(gs.meta, hand, gpath)
    if meta.get("hand") and meta["hand"] != h.name:
        raise CordexError(results_path, f"results are of hand '{meta['hand']}', the grasp set {gpath} of '{h.name}'")
    if list(meta.get("directions") or protocol.directions) != list(protocol.directions):
        raise CordexError(results_path, "its directions and its protocol's differ")
    gi = np.asarray(arr["grasp_index"], np.int64)
    if len(gi) and (gi.min() < 0 or gi.max() >= len(gs)):
        raise CordexError(results_path, f"grasp indices up to {int(gi.max())} for a grasp set of {len(gs)} grasps ({gpath})")
    gs = gs.within_limits(h, gpath, clamp=True)  # as a verification with --clamp saw them (a refused one never got results)
    device = init_warp(device)

    rows = draw_sample(arr["success"], cfg.sample, cfg.seed, cfg.stratify)
    idx = gi[rows]
    oi = gs.arrays["object_index"][idx].astype(np.int64)
    objects = gs.meta["objects"]
    paths = check_grasp_objects(gs, gpath, {objects[o]["id"] for o in np.unique(oi)})
    ref_sub = int(cfg.substeps or protocol.substeps)
    bound = ejection_bound(protocol)
    used = list(dict.fromkeys(oi.tolist()))
    obj_files = []
    for o in used:
        p = paths[objects[o]["id"]]
        obj_files.append((p, read_object_usd(p)))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cordex_crosscheck_") as tmp:
        if hand_file and hand_file.endswith((".usd", ".usda", ".usdc")):
            hand_usd = hand_file
        else:
            hand_usd = os.path.join(tmp, f"{h.name}.usda")
            export_hand(h, "usd", hand_usd)
        say = None if log is None else (lambda j, st: log(
            f"grasp {int(idx[j])} ({objects[int(oi[j])]['id']}): batched {'stable' if arr['stable'][rows[j]] else 'unstable'}, "
            f"{REFERENCE} {'stable' if st else 'unstable'}"))
        a = gs.arrays
        sim = simulate_reference(h, hand_usd, obj_files, [used.index(o) for o in oi.tolist()], a["root_pos"][idx],
                                 a["root_quat"][idx], a["q"][idx], protocol, ref_sub, device, say)
    r_disp, r_rot, r_stable, r_ejected = sim["displacement"], sim["rotation"], sim["stable"], sim["ejected"]
    r_pushed = sim.get("pushed", np.ones(np.shape(r_disp), bool))
    seconds = time.perf_counter() - t0

    b_stable = arr["stable"][rows].astype(bool)
    # the batch's own verdict: where a second opinion (verify.second_opinion) rejected a grasp, the batch had accepted it
    b_success = arr["success"][rows].astype(bool) | (np.asarray(arr["second_opinion"])[rows] == 0)
    pen = np.asarray(arr["penetration"][rows], np.float64)
    pen_ok = np.ones(len(rows), bool) if protocol.max_penetration is None else pen <= protocol.max_penetration
    geometric = arr["functional"][rows].astype(bool) & ~arr["avoid_contact"][rows].astype(bool) & pen_ok
    r_success = r_stable & ~r_ejected & geometric
    per_grasp, disagreements = [], []
    for j, r in enumerate(rows.tolist()):
        oid = objects[int(oi[j])]["id"]
        row = {"grasp_index": int(idx[j]), "object": oid,
               "batched_stable": bool(b_stable[j]), "reference_stable": bool(r_stable[j]),
               "batched_success": bool(b_success[j]), "reference_success": bool(r_success[j]),
               "batched_ejected": bool(arr["ejected"][r]), "reference_ejected": bool(r_ejected[j]),
               "batched_displacement_mm": _mm(arr["displacement"][r]), "reference_displacement_mm": _mm(r_disp[j]),
               "batched_failure": str(arr["failure"][r])}
        per_grasp.append(row)
        if b_stable[j] != r_stable[j] or b_success[j] != r_success[j]:
            if b_stable[j] != r_stable[j]:
                why = _reason({"stable": b_stable[j], "displacement": arr["displacement"][r], "rotation": arr["rotation"][r],
                               "failure": row["batched_failure"], "pushed": arr["pushed"][r]},
                              {"stable": r_stable[j], "displacement": r_disp[j], "rotation": r_rot[j], "pushed": r_pushed[j]},
                              protocol, bound)
            else:
                why = (f"stable in both; the results' success ({bool(b_success[j])}) does not follow from their own "
                       f"checks (failure: '{row['batched_failure']}')")
            disagreements.append({**row, "reason": why})
    return {"format": FORMAT, "version": VERSION, "results": results_path, "grasps": gpath, "hand": h.name, "device": str(device),
            "settings": cfg.to_dict(), "total": len(res), "sampled": len(rows), "indices": idx.tolist(),
            "batched": {"backend": str(protocol.backend), "substeps": protocol.substeps, "dt": protocol.dt, "mode": str(protocol.mode)},
            "reference": {"backend": "mujoco_cpu", "substeps": ref_sub, "dt": protocol.dt, "runs_per_grasp": sim["runs_per_grasp"]},
            "directions": list(protocol.directions), "max_displacement_m": protocol.max_displacement,
            "geometric_checks": "functional, avoidance contact and initial penetration are taken from the results",
            "stable": _confusion(b_stable, r_stable), "success": _confusion(b_success, r_success),
            "disagreements": disagreements, "per_grasp": per_grasp, "seconds": round(seconds, 3)}


def format_report(s: dict) -> str:
    """The human summary of :func:`crosscheck`: the agreement line and a table of the disagreements."""
    st, su = s["stable"], s["success"]
    lines = [f"{REFERENCE} ({s['reference']['substeps']} substeps) against the batched verifier ({s['batched']['substeps']} "
             f"substeps) on {s['sampled']} of {s['total']} grasps of {s['results']}: stable agrees on {st['agree']} / "
             f"{s['sampled']} ({100 * st['agreement']:.0f} %), success on {su['agree']} / {s['sampled']} "
             f"({100 * su['agreement']:.0f} %); {s['seconds']:.1f} s on {s['device']}",
             f"  stable in both {st['both']}, batched only {st['batched_only']}, {REFERENCE} only {st['reference_only']}, "
             f"neither {st['neither']} (functional and avoidance checks from the results)"]
    if s["disagreements"]:
        lines.append(f"  {'grasp':>6s} {'object':24s} {'batched':>9s} {REFERENCE:>9s} {'max mm b':>9s} {'max mm C':>9s}  reason")
        def verdict(stable, success):
            return "success" if success else ("stable" if stable else "unstable")

        for d in s["disagreements"]:
            mb, mr = (np.array(d[k], np.float64) for k in ("batched_displacement_mm", "reference_displacement_mm"))
            mb, mr = (float(np.nanmax(x)) if np.isfinite(x).any() else float("nan") for x in (mb, mr))
            lines.append(f"  {d['grasp_index']:6d} {d['object'][:24]:24s} {verdict(d['batched_stable'], d['batched_success']):>9s} "
                         f"{verdict(d['reference_stable'], d['reference_success']):>9s} {mb:9.1f} {mr:9.1f}  {d['reason']}")
    return "\n".join(lines)


__all__ = ["CrosscheckConfig", "crosscheck", "draw_sample", "format_report", "reference_config", "simulate_reference"]
