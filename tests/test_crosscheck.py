"""The MuJoCo C cross-check of verification results: counts, planted mismatches, bad input.

The grasps are tests/test_verify.py's: the Inspire hand closed on the bar, the same grasp opened,
and moved away from the bar (one success, two failures), verified with a short protocol.
"""

import json
import os

import numpy as np
import pytest
from test_verify import SHORT, _grasp_file, _variants, bar_asset

from cordex_warp.errors import CordexError


@pytest.fixture(scope="module")
def verified(tmp_path_factory, hands, device):
    """(grasp set, results) of the three bar grasps, verified with the short protocol."""
    from cordex_warp.scenes.object_usd import write_object_usd
    from cordex_warp.verify import VerifyConfig, verify_grasp_set

    d = tmp_path_factory.mktemp("crosscheck")
    a = bar_asset()
    obj = str(d / "bar.usda")
    write_object_usd(a, obj)
    h = hands["inspire"]
    gp = _grasp_file(d / "g.npz", h, obj, *_variants(h))
    out = str(d / "res.npz")
    verify_grasp_set(gp, out, VerifyConfig(**SHORT), device=device, batch=3)
    return gp, out


def _check_counts(s):
    for key in ("stable", "success"):
        c = s[key]
        assert c["both"] + c["batched_only"] + c["reference_only"] + c["neither"] == s["sampled"]
        assert c["agree"] == c["both"] + c["neither"]
        assert 0.0 <= c["agreement"] <= 1.0
    assert len(s["per_grasp"]) == len(s["indices"]) == s["sampled"]
    assert len(s["disagreements"]) == sum(r["batched_stable"] != r["reference_stable"] or
                                          r["batched_success"] != r["reference_success"] for r in s["per_grasp"])


def test_crosscheck_samples_both_verdicts_and_counts_add_up(verified, device):
    from cordex_warp.crosscheck import crosscheck, format_report
    from cordex_warp.verify import VerifyResults

    gp, out = verified
    assert list(VerifyResults.load(out).arrays["success"]) == [True, False, False]
    s = crosscheck(out, sample=2, seed=0, substeps=2, device=device)  # the grasp set from the results' meta
    assert s["sampled"] == 2 and s["total"] == 3 and os.path.samefile(s["grasps"], gp)
    assert 0 in s["indices"]  # stratified: the only success is drawn, with one failure
    assert s["reference"] == {"backend": "mujoco_cpu", "substeps": 2, "dt": 0.01, "runs_per_grasp": 1}
    _check_counts(s)
    for r in s["per_grasp"]:
        assert len(r["batched_displacement_mm"]) == len(r["reference_displacement_mm"]) == 6
    json.dumps(s, allow_nan=False)  # strict JSON
    text = format_report(s)
    assert "stable agrees on" in text and "of 3 grasps" in text


def test_a_planted_mismatch_is_reported_with_its_grasp(verified, tmp_path, device):
    from cordex_warp.crosscheck import crosscheck, format_report
    from cordex_warp.verify import VerifyResults

    gp, out = verified
    r = VerifyResults.load(out)
    arrays = dict(r.arrays)
    arrays["stable"] = arrays["stable"].copy()
    arrays["stable"][2] = True  # the hand 8 cm from the bar "held" it: the reference lets it drift away
    planted = str(tmp_path / "planted.npz")
    VerifyResults(r.meta, arrays).save(planted)
    s = crosscheck(planted, gp, sample=3, substeps=2, device=device)  # results moved: the grasp set given
    _check_counts(s)
    d = {x["grasp_index"]: x for x in s["disagreements"]}
    assert 2 in d and d[2]["batched_stable"] and not d[2]["reference_stable"]
    assert "does not match their own displacements" in d[2]["reason"]
    assert max(x for x in d[2]["reference_displacement_mm"] if x is not None) > 20.0  # nothing holds the bar (null: not pushed)
    assert s["stable"]["batched_only"] >= 1
    assert "     2 " in format_report(s)


def test_crosscheck_bad_input_raises(verified, tmp_path, hands, device):
    from cordex_warp.crosscheck import CrosscheckConfig, crosscheck

    gp, out = verified
    with pytest.raises(CordexError, match="no such file"):
        crosscheck(str(tmp_path / "missing.npz"), device=device)
    with pytest.raises(CordexError, match="must be >= 1"):
        crosscheck(out, sample=0, device=device)
    with pytest.raises(CordexError, match="must be an integer"):
        crosscheck(out, sample=1.5, device=device)
    with pytest.raises(CordexError, match="must be >= 0"):
        CrosscheckConfig(substeps=-1)
    # results of another grasp set
    h = hands["inspire"]
    rp, rq, q = _variants(h)
    with np.load(gp) as z:
        obj = json.loads(str(z["meta"]))["objects"][0]["path"]
    other = _grasp_file(tmp_path / "other.npz", h, os.path.join(os.path.dirname(gp), obj), rp[:2], rq[:2], q[:2])
    with pytest.raises(CordexError, match="another grasp set"):
        crosscheck(out, other, sample=1, device=device)
    # moved away from their grasp set, without --grasps
    import shutil

    moved = str(tmp_path / "elsewhere" / "res.npz")
    os.makedirs(os.path.dirname(moved))
    shutil.copy(out, moved)
    with pytest.raises(CordexError, match="is missing"):
        crosscheck(moved, sample=1, device=device)
    with pytest.raises(CordexError):  # not a results file
        crosscheck(gp, sample=1, device=device)


def test_reference_config_keeps_the_protocol_and_splits_parallel_pushes():
    from cordex_warp.crosscheck import reference_config
    from cordex_warp.verify import VerifyConfig, ejection_bound

    p = VerifyConfig(friction=2.0, ke=500.0, push_steps=30)
    (c,) = reference_config(p, 8)
    assert (c.backend, c.substeps, c.friction, c.ke, c.push_steps, c.directions) == ("mujoco_cpu", 8, 2.0, 500.0, 30, p.directions)
    assert reference_config(p)[0].substeps == p.substeps
    par = VerifyConfig(mode="parallel")
    cs = reference_config(par, 4)
    assert [x.directions for x in cs] == [(d,) for d in par.directions] and all(x.mode == "sequence" for x in cs)
    # one push from the closed grasp: the same ejection bound per direction as the parallel protocol's
    np.testing.assert_allclose([ejection_bound(x)[0] for x in cs], ejection_bound(par))


def test_the_sample_is_seeded_and_holds_successes_and_failures():
    from cordex_warp.crosscheck import draw_sample

    success = np.zeros(100, bool)
    success[[3, 50]] = True  # 2 % succeed: a proportional sample of 10 would hold none
    a = draw_sample(success, 10, seed=4)
    assert len(a) == 10 and len(set(a.tolist())) == 10 and success[a].sum() == 1
    np.testing.assert_array_equal(a, draw_sample(success, 10, seed=4))
    assert not np.array_equal(a, draw_sample(success, 10, seed=5))
    assert success[draw_sample(success, 10, 0, stratify=False)].sum() <= 2
    assert len(draw_sample(success, 500, 0)) == 100  # all of them, once
    assert draw_sample(np.ones(5, bool), 3, 0).tolist() == sorted(draw_sample(np.ones(5, bool), 3, 0).tolist())


def test_disagreement_reasons_name_the_simulator_and_the_push():
    from cordex_warp.crosscheck import _reason
    from cordex_warp.verify import VerifyConfig, ejection_bound

    cfg = VerifyConfig()
    bound = ejection_bound(cfg)
    held = {"stable": True, "displacement": np.full(6, 0.004), "rotation": np.zeros(6)}
    slid = {"stable": False, "displacement": np.array([0.004, 0.03, 0.05, 0.06, 0.06, 0.07]), "rotation": np.zeros(6)}
    thrown = {"stable": False, "displacement": np.array([26.0, 60, 90, 120, 150, 160]), "rotation": np.zeros(6)}
    nan = {"stable": False, "displacement": np.full(6, np.nan), "rotation": np.zeros(6)}
    assert _reason(held, slid, cfg, bound).startswith("slid in MuJoCo C only: 30.0 mm after +y")
    assert _reason(slid, held, cfg, bound).startswith("slid in batched only: 30.0 mm after +y")
    assert _reason(held, thrown, cfg, bound).startswith("MuJoCo C ejected the object (26.00 m after +x")
    assert _reason(held, nan, cfg, bound).startswith("MuJoCo C diverged")
    assert "does not match their own displacements" in _reason(dict(slid, stable=True), held, cfg, bound)


def test_a_second_opinion_fails_the_grasps_mujoco_c_does_not_hold(tmp_path, hands, exported, device, monkeypatch):
    """``verify.second_opinion``: only the grasps a batch accepts are re-simulated in MuJoCo C, and its
    verdict is the cross-check's own; a grasp it does not hold fails, its failure naming the second
    opinion, while the batch's own measurements stay; the results file and the job's counts keep it."""
    from cordex_warp import crosscheck
    from cordex_warp.scenes.object_usd import write_object_usd
    from cordex_warp.verify import OPINION_ACCEPTED, OPINION_NONE, OPINION_REJECTED, Verifier, VerifyConfig, VerifyResults, verify_grasp_set

    a = bar_asset()
    obj = str(tmp_path / "bar.usda")
    write_object_usd(a, obj)
    h = hands["inspire"]
    rp, rq, q = _variants(h)
    cfg = VerifyConfig(**SHORT, second_opinion=True, second_opinion_substeps=2)
    real, asked = crosscheck.simulate_reference, []

    def spy(hand, hand_usd, objects, grasp_object, root_pos, *args, **kw):
        asked.append(len(root_pos))
        return real(hand, hand_usd, objects, grasp_object, root_pos, *args, **kw)

    monkeypatch.setattr(crosscheck, "simulate_reference", spy)
    v = Verifier(h, exported[("inspire", "usd")], obj, a, 3, cfg, device)
    r = v.run(rp, rq, q)
    assert asked == [1] and list(r["second_opinion"][1:]) == [OPINION_NONE] * 2  # the bad controls are never asked
    ref = real(h, exported[("inspire", "usd")], [(obj, a)], [0], rp[:1], rq[:1], q[:1], cfg, 2, device)
    held = bool(ref["stable"][0] and not ref["ejected"][0])
    assert r["second_opinion"][0] == (OPINION_ACCEPTED if held else OPINION_REJECTED) and r["success"][0] == held

    def never(hand, hand_usd, objects, grasp_object, root_pos, *args, **kw):
        n = len(root_pos)
        disp = np.zeros((n, 6))
        disp[:, 1] = 0.05  # slid 5 cm under the +y push
        return {"displacement": disp, "rotation": np.zeros((n, 6)), "stable": np.zeros(n, bool), "ejected": np.zeros(n, bool),
                "runs_per_grasp": 1}

    monkeypatch.setattr(crosscheck, "simulate_reference", never)
    r = v.run(rp, rq, q)
    assert list(r["second_opinion"]) == [OPINION_REJECTED, OPINION_NONE, OPINION_NONE] and not r["success"].any()
    # named as judge names it: under the short protocol's pushes a 5 cm slide is beyond their reach, so thrown too
    assert r["stable"][0] and r["functional"][0] and r["failure"][0] == "second_opinion:unstable:+y;ejected:+y"
    gp = _grasp_file(tmp_path / "g.npz", h, obj, rp, rq, q)
    out = str(tmp_path / "res.npz")
    s = verify_grasp_set(gp, out, cfg, device=device, batch=3)
    assert s["success"] == 0 and s["second_opinion_rejected"] == 1
    back = VerifyResults.load(out)
    assert list(back.arrays["second_opinion"]) == [OPINION_REJECTED, OPINION_NONE, OPINION_NONE]
    assert back.meta["protocol"]["second_opinion"] is True
    # the cross-check of such results compares the batch's own verdict: the grasp it accepted, MuJoCo C did not
    c = crosscheck.crosscheck(out, gp, sample=3, substeps=2, device=device)
    first = next(r for r in c["per_grasp"] if r["grasp_index"] == 0)
    assert first["batched_success"] and not first["reference_success"] and c["success"]["batched_only"] == 1


def test_the_reference_regularizes_contacts_with_the_batch_s_body_weights(tmp_path, hands, exported, device):
    """MuJoCo C and MuJoCo Warp derive ``body_invweight0`` (which sets every contact's regularization) from the
    same model, but a link whose centre of mass sits on its joint axes (the hands' proximal phalanges) gets no
    translational weight in MuJoCo C, and MuJoCo Warp's in its place: the reference takes MuJoCo Warp's, so that
    its contacts with those links are not hard constraints (benchmarks/NOTES_verify.md)."""
    from cordex_warp.scenes.object_usd import write_object_usd
    from cordex_warp.verify import Verifier, VerifyConfig

    a = bar_asset()
    obj = str(tmp_path / "bar.usda")
    write_object_usd(a, obj)
    for name in ("shadow", "inspire"):
        h, hand_usd = hands[name], exported[(name, "usd")]
        ref = Verifier(h, hand_usd, obj, a, 1, VerifyConfig(**SHORT, backend="mujoco_cpu"), device).solver.mj_model
        own = Verifier(h, hand_usd, obj, a, 1, VerifyConfig(**SHORT, backend="mujoco_warp"), device).solver
        assert np.allclose(ref.body_invweight0, own.mjw_model.body_invweight0.numpy()[0], rtol=1e-5, atol=1e-6), name
        assert (ref.body_invweight0[ref.body_dofnum > 0] > 0).all(), name  # every body that moves has weight
