"""Verification in Newton: good grasps hold, bad ones fail, regions are judged, jobs resume.

The test grasps are built independently of the adaptation stage: the hand is placed with the
bar in front of its palm and each closing actuator is advanced until one of its links comes
within 0.5 mm of the box (analytic box distance of the hand's primitives, NumPy only).
"""

import json
import os

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from cordex_warp.cli import main
from cordex_warp.errors import CordexError
from cordex_warp.grasps import save_grasps
from cordex_warp.objects.asset import ObjectAsset
from cordex_warp.scenes.object_usd import write_object_usd
from cordex_warp.transforms import quat_to_mat

HALF = np.array([0.05, 0.0175, 0.0175])  # the bar: 10 x 3.5 x 3.5 cm, 500 kg/m^3
# hand placements (object centre in the palm frame) and starting thumb rotation found to give
# a wrapping grasp for each hand
# per hand: the bar's centre in the palm frame, and the joints set before the fingers close on it (the thumb turned
# or swung across the palm into opposition: those joints do not squeeze)
PLACEMENT = {"shadow": (np.array([-0.02, -0.03, 0.08]), {"THJ3": 0.6}),
             "inspire": (np.array([0.02, -0.05, 0.12]), {"thumb_yaw_joint": 1.3})}
SHORT = dict(close_steps=60, push_steps=12)


def _box_sdf(x, half):
    e = np.abs(x) - half
    return np.linalg.norm(np.maximum(e, 0), axis=-1) + np.minimum(e.max(-1), 0)


def _geom_core(g, n=9):
    if g.kind in ("capsule", "cylinder"):
        z = np.linspace(-g.size[1], g.size[1], n)
        return np.stack([np.zeros(n), np.zeros(n), z], 1), g.size[0]
    if g.kind == "sphere":
        return np.zeros((1, 3)), g.size[0]
    u = np.linspace(-1, 1, 5)
    grid = np.stack(np.meshgrid(u, u, u), -1).reshape(-1, 3)
    return grid[np.abs(grid).max(1) == 1] * np.asarray(g.size), 0.0


def hand_box_clearance(h, rp, rq, q, links=None, centre=np.zeros(3), half=HALF):
    R, P = h.fk_numpy(rp[None], rq[None], q[None])
    best = np.inf
    for g in h.geoms:
        if links is None or g.link in links:
            pts, r = _geom_core(g)
            x = pts @ (R[0, g.link] @ quat_to_mat(g.pose.q)).T + R[0, g.link] @ g.pose.p + P[0, g.link]
            best = min(best, _box_sdf(x - centre, half).min() - r)
    return best


def closing_grasp(h):
    """(root_pos, root_quat, q): the hand closed on the bar from its placement."""
    centre, placed = PLACEMENT[h.name]
    rp, rq = -centre, np.array([1.0, 0, 0, 0])
    q = h.open_pose.copy()
    for name, value in placed.items():
        q[h.actuated.index(name)] = value
    for a in range(h.dof):
        if not h.squeeze_joints[a]:
            continue
        links = {i for i in range(h.num_links) if h.link_joint[i] >= 0 and h.joint_src[h.link_joint[i]] == a}
        while True:
            qn = np.clip(q + 0.01 * h.close_direction * (np.arange(h.dof) == a), h.lower, h.upper)
            if np.allclose(qn, q) or hand_box_clearance(h, rp, rq, qn, links) < 5e-4:
                break
            q = qn
    return rp, rq, q


def bar_asset(functional="all", avoid=None, fingers=("thumb", "index")):
    return box_asset("bar", HALF, 500.0, functional, avoid, fingers)


@pytest.fixture(scope="module")
def bar(tmp_path_factory):
    d = tmp_path_factory.mktemp("verify")
    a = bar_asset()
    p = str(d / "bar.usda")
    write_object_usd(a, p)
    return a, p


def _variants(h):
    """The closed grasp, the same grasp with the hand opened, and moved away (over 5 cm) from the bar."""
    rp, rq, q = closing_grasp(h)
    away = rp + np.array([0.0, 0.08, -0.08])  # 8 cm back along the palm normal and 8 cm down the wrist
    return (np.stack([rp, rp, away]), np.stack([rq] * 3), np.stack([q, h.open_pose, q]))


@pytest.mark.parametrize("name", ["inspire", "shadow"])
def test_good_grasp_holds_in_all_six_directions_opened_or_moved_away_fails(hands, exported, bar, name, device, on_cpu):
    from cordex_warp.verify import Verifier

    h = hands[name]
    rp, rq, q = _variants(h)
    assert -0.002 < hand_box_clearance(h, rp[0], rq[0], q[0]) < 0.001  # the closed grasp touches the bar
    assert hand_box_clearance(h, rp[2], rq[2], q[2]) > 0.02  # moved away: clear of the bar
    v = Verifier(h, exported[(name, "usd")], bar[1], bar[0], 3, device=device)  # the default (D(R,O)) protocol
    r = v.run(rp, rq, q)
    assert r["displacement"].shape == (3, 6)
    assert r["stable"][0] and np.all(r["displacement"][0] < 0.02), r["displacement"][0]
    assert r["functional"][0] and r["success"][0] and r["failure"][0] == ""
    assert not r["stable"][1] and not r["stable"][2]
    assert r["failure"][1].startswith("unstable") and r["failure"][2].startswith("unstable")
    # an untouched free object under 0.5 x mass N for 100 steps of 10 ms moves 0.25 m along the first push
    assert r["displacement"][2, 0] == pytest.approx(0.5 * 0.5 * 1.0 ** 2, rel=0.1)
    # a grasp that failed a push is pushed no more (verify.early_exit): the held one took all six
    assert r["pushed"][0].all() and r["pushed"][2].tolist() == [True] + [False] * 5
    assert np.isnan(r["displacement"][2, 1:]).all() and not r["ejected"].any()
    # the whole protocol (early_exit off): the same verdicts; the held grasp's numbers are the same, and the untouched
    # bar, carried on by the later pushes, stays within their reach: never ejected, as neither grasp is
    from cordex_warp.verify import VerifyConfig, ejections

    full = Verifier(h, exported[(name, "usd")], bar[1], bar[0], 3, VerifyConfig(early_exit=False), device=device).run(rp, rq, q)
    for k in ("success", "stable", "functional", "ejected"):
        np.testing.assert_array_equal(full[k], r[k], err_msg=k)
    # the failures name the directions pushed: all six in full, the first alone here
    assert full["failure"][2].startswith("unstable:+x,+y,+z,-x,-y,-z") and r["failure"][2].startswith("unstable:+x;")
    assert full["pushed"].all()
    assert_same_results({"d": full["displacement"][0]}, {"d": r["displacement"][0]}, on_cpu)
    assert np.all(full["displacement"][2] > 0.2) and not full["ejected"].any()
    np.testing.assert_array_equal(full["ejected"], ejections(full["displacement"], VerifyConfig()).any(axis=1))
    assert r["penetration"][2] == 0.0 and r["penetration"][0] < 0.01
    # the held bar barely moves while the hand closes; the untouched one is not moved by the closing at all
    assert r["closing_displacement"][0] < 0.005 and r["closing_displacement"][2] < 1e-6
    # the grasp touches the region (the whole bar) before any step (within the 0.5 mm closing gap plus the
    # region samples' spacing); moved away, 2 cm and more
    fingers = [h.fingers.index(f) for f in ("thumb", "index")]
    assert np.all(r["grasp_finger_distance"][0, fingers] < 0.003) and np.all(r["grasp_finger_distance"][2, fingers] > 0.02)
    assert not r["functional_at_grasp"][2]  # moved away, off the region before any step


def test_mujoco_warp_contacts_judge_the_same_grasps_alike(hands, exported, bar, device):
    """``verify.backend=mujoco_warp``: the batch simulated with MuJoCo's own contacts (every substep)
    gives the good grasp, the opened hand and the moved-away hand the verdicts of the default backend."""
    from cordex_warp.verify import Verifier, VerifyConfig

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    r = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 3, VerifyConfig(backend="mujoco_warp"), device=device).run(rp, rq, q)
    assert r["stable"].tolist() == [True, False, False] and r["success"][0], r["displacement"]
    assert r["displacement"][2, 0] == pytest.approx(0.25, rel=0.1)  # the free object's reach under the first push


def test_mujoco_warp_contacts_refuse_batches_mixing_objects(hands, exported, three_objects, device):
    from cordex_warp.verify import MixedVerifier, VerifyConfig

    with pytest.raises(CordexError, match="one object per batch"):
        MixedVerifier(hands["inspire"], exported[("inspire", "usd")], three_objects[:2], [0, 1], VerifyConfig(backend="mujoco_warp"),
                      device)


# the Inspire's fingers curled (1.2 rad) with the bar just in front of their tips: opening them 25 % swings the
# index and middle tips into the bar (found by a search with hand_box_clearance), the hand otherwise clear of it
CURLED_BAR_CENTRE = np.array([-0.0097, -0.0645, 0.1242])


def _curled_grasp(h):
    q = h.open_pose.copy()
    q[:4], q[4], q[5] = 1.2, 1.3, 0.0
    return -CURLED_BAR_CENTRE, np.array([1.0, 0, 0, 0]), q


def _chain_links(h, a):
    return {i for i in range(h.num_links) if h.link_joint[i] >= 0 and h.joint_src[h.link_joint[i]] == a}


def test_with_an_open_clearance_each_finger_opens_only_as_far_as_it_stays_out_of_the_object(hands, exported, bar, device):
    from cordex_warp.verify import Verifier, VerifyConfig

    h = hands["inspire"]
    rp0, rq0, q0 = _curled_grasp(h)
    assert 0.0 < hand_box_clearance(h, rp0, rq0, q0) < 0.003  # the curled hand touches nothing
    rp1, rq1, q1 = closing_grasp(h)
    rp, rq, q = np.stack([rp0, rp1, rp1]), np.stack([rq0, rq1, rq1]), np.stack([q0, q1, h.open_pose])
    closing = np.nonzero(h.close_direction)[0]
    q_open = np.where(h.close_direction != 0, h.open_pose, q)
    default = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 3, VerifyConfig(**SHORT), device).run(rp, rq, q)
    np.testing.assert_array_equal(default["start_opening"][:, closing], 0.25)  # D(R,O): every closing joint 25 %
    # ... which drives the curled index into the bar
    opened = np.clip(q0 + 0.25 * (q_open[0] - q0), h.lower, h.upper)
    assert hand_box_clearance(h, rp0, rq0, opened, _chain_links(h, 0)) < -0.005
    cfg = VerifyConfig(open_clearance=0.0005, **SHORT)
    assert cfg.to_dict()["open_clearance"] == 0.0005  # recorded in every results file's protocol
    r = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 3, cfg, device).run(rp, rq, q)
    f = r["start_opening"]
    assert f[0, 0] < 0.25 and f[0, 1] < 0.25  # the curled index and middle open less
    np.testing.assert_array_equal(f[1:, closing], 0.25)  # fingers that open away from the bar open fully
    assert np.all(f[:, h.close_direction == 0] == 0.0)
    for i in range(3):  # at its start every finger is (analytically) no deeper in the bar than at the grasp
        start = np.clip(q[i] + f[i] * (q_open[i] - q[i]), h.lower, h.upper)
        for a in closing:
            links = _chain_links(h, a)
            at_grasp = hand_box_clearance(h, rp[i], rq[i], q[i], links)
            assert hand_box_clearance(h, rp[i], rq[i], start, links) > min(at_grasp, 0.0) - 0.0005 - 0.0005, (i, a)
    # the verdicts the clamp does not touch: same initial penetration, and the opened hand still starts open
    np.testing.assert_array_equal(r["penetration"], default["penetration"])


def test_opened_and_moved_away_controls_fail_with_an_open_clearance(hands, exported, bar, device):
    from cordex_warp.verify import Verifier, VerifyConfig

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    r = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 3, VerifyConfig(open_clearance=0.0005), device).run(rp, rq, q)
    assert r["success"].tolist() == [True, False, False], r["failure"]


def count_graph_replays(monkeypatch) -> list:
    """Records every ``wp.capture_launch`` (one replay of a captured graph) from here to the test's end."""
    import warp as wp

    replays, capture_launch = [], wp.capture_launch

    def counted(graph, *args, **kwargs):
        replays.append(graph)
        return capture_launch(graph, *args, **kwargs)

    monkeypatch.setattr(wp, "capture_launch", counted)
    return replays


def test_result_of_a_grasp_does_not_depend_on_its_batch(hands, exported, bar, device, on_cpu, monkeypatch):
    from cordex_warp.verify import Verifier, VerifyConfig

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    cfg = VerifyConfig(**SHORT)
    replays = count_graph_replays(monkeypatch)
    alone = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 1, cfg, device).run(rp[:1], rq[:1], q[:1])
    mixed = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 4, cfg, device)
    together = mixed.run(rp[[2, 0, 1]], rq[[2, 0, 1]], q[[2, 0, 1]])

    def grasp(r, i):
        return {k: r[k][i] for k in ("displacement", "rotation", "penetration", "finger_distance")}

    assert_same_results(grasp(together, 1), grasp(alone, 0), on_cpu, cpu_atol=1e-6)
    # a padded, shorter batch on the same model: the same numbers again
    again = mixed.run(rp[:1], rq[:1], q[:1])
    assert_same_results(grasp(again, 0), grasp(alone, 0), on_cpu, keys=("displacement",), cpu_atol=1e-6)
    # more grasps than worlds: one world runs the three in turn, each taking it as the last leaves it (the
    # opened hand and the moved-away one after their first push), with the numbers of a world each
    one = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 1, cfg, device)
    assert one.worlds == 1
    turn = one.run(rp[[2, 0, 1]], rq[[2, 0, 1]], q[[2, 0, 1]])
    for k in ("success", "stable", "functional", "failure", "pushed"):
        np.testing.assert_array_equal(turn[k], together[k], err_msg=k)
    for i in range(3):
        assert_same_results(grasp(turn, i), grasp(together, i), on_cpu, cpu_atol=1e-6)
    assert turn["pushed"][1].all() and turn["pushed"][[0, 2]].sum(axis=1).max() < 6  # the short pushes take a few to fail
    # on a GPU every step replays the CUDA graph recorded at a model's first step (the second run
    # of the same model too); the CPU steps with plain launches
    steps = 3 * (cfg.close_steps + len(cfg.directions) * cfg.push_steps) + 3 * cfg.close_steps + 8 * cfg.push_steps
    assert (len(replays) == 0) if on_cpu else (len(replays) >= steps)


def test_capacities_that_hold_every_contact_change_nothing_and_an_overflow_is_never_a_success(hands, exported, bar, device,
                                                                                              on_cpu):
    """The contact and constraint capacities (verify.contacts_per_world, constraints_per_world,
    pipeline_contacts_per_world) size buffers, not physics: smaller ones that still hold every contact give
    the same results; a world whose contacts or rows did not fit is flagged and fails, naming the buffer."""
    from cordex_warp.verify import Verifier, VerifyConfig, capacity_overflow_bits

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    run = lambda **kw: Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 3, VerifyConfig(**SHORT, **kw),  # noqa: E731
                                device).run(rp, rq, q)
    default = run()
    assert default["stable"].tolist() == [True, False, False] and not default["overflow"].any()
    small = run(pipeline_contacts_per_world=24, contacts_per_world=24, constraints_per_world=96)
    assert not small["overflow"].any()
    assert_same_results({k: small[k] for k in ("displacement", "rotation", "stable", "success", "failure")},
                        {k: default[k] for k in ("displacement", "rotation", "stable", "success", "failure")}, on_cpu)
    # the held bar's contacts (a dozen or so) do not fit in 2 slots and 6 rows: its world overflows and fails
    tiny = run(contacts_per_world=2, constraints_per_world=6)
    assert tiny["overflow"][0] != 0 and (tiny["overflow"][0] & ~capacity_overflow_bits()) == 0
    assert not tiny["stable"][0] and not tiny["success"][0]
    assert tiny["failure"][0].startswith("overflow:") and "nefc" in tiny["failure"][0], tiny["failure"][0]
    # the collision pipeline's buffer is shared by the batch: when it overflows, every world is flagged
    shared = run(pipeline_contacts_per_world=1)
    assert (shared["overflow"] != 0).all() and not shared["success"].any()
    assert all("contact_pipeline" in f for f in shared["failure"]), shared["failure"]
    # a cross-check names the overflow as the reason the batch called the grasp unstable
    from cordex_warp.crosscheck import _reason

    why = _reason({"stable": False, "displacement": default["displacement"][0], "rotation": default["rotation"][0],
                   "failure": tiny["failure"][0]}, {"stable": True, "displacement": default["displacement"][0],
                                                    "rotation": default["rotation"][0]}, VerifyConfig(**SHORT), np.full(6, 1.0))
    assert "overflowed" in why, why


def test_the_solver_settings_reach_mujoco_warp_and_conjugate_gradient_judges_the_bar_alike(hands, exported, bar, device):
    """verify.solver and verify.tolerance are MuJoCo Warp's options (not only names in a config), and the
    cheaper-per-iteration conjugate-gradient solve still holds the closed bar and lets the opened and
    moved-away controls go."""
    import mujoco

    from cordex_warp.verify import Verifier, VerifyConfig

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    v = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 3, VerifyConfig(**SHORT, solver="cg", tolerance=1e-6), device)
    opt = v.solver.mjw_model.opt
    assert int(opt.solver) == int(mujoco.mjtSolver.mjSOL_CG)
    assert np.allclose(opt.tolerance.numpy(), 1e-6)
    r = v.run(rp, rq, q)
    assert r["stable"].tolist() == [True, False, False], r["failure"]
    assert not r["success"][1:].any()


def test_functional_and_avoidance_regions_are_judged(hands, exported, bar, device, on_cpu):
    from cordex_warp.verify import Verifier, VerifyConfig

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    cfg = VerifyConfig(**SHORT)
    # each face of the bar as a thin box: the one farthest from the hand, the one the index finger touches
    normals = np.vstack([np.eye(3), -np.eye(3)])
    slab = [(n * HALF, np.where(n != 0, 1e-4, HALF)) for n in normals]
    clear = [hand_box_clearance(h, rp[0], rq[0], q[0], None, c, hh) for c, hh in slab]
    index_links = {i for i, l in enumerate(h.links) if l.name.startswith("index")}
    near_index = [hand_box_clearance(h, rp[0], rq[0], q[0], index_links, c, hh) for c, hh in slab]
    far_end, touched = normals[int(np.argmax(clear))], normals[int(np.argmin(near_index))]
    assert max(clear) > 0.01 and min(near_index) < 0.001
    cases = {
        "clean": bar_asset("all", avoid=far_end),
        "finger_on_avoid": bar_asset("all", avoid=touched),
        "functional_elsewhere": bar_asset(far_end),
    }
    out = {}
    for k, asset in cases.items():
        out[k] = Verifier(h, exported[("inspire", "usd")], bar[1], asset, 1, cfg, device).run(rp[:1], rq[:1], q[:1])
    assert out["clean"]["functional"][0] and not out["clean"]["avoid_contact"][0]
    assert out["clean"]["avoid_distance"][0] > 0.005
    assert out["finger_on_avoid"]["avoid_contact"][0] and not out["finger_on_avoid"]["success"][0]
    assert "avoid_contact" in out["finger_on_avoid"]["failure"][0]
    assert not out["functional_elsewhere"]["functional"][0] and "not_functional" in out["functional_elsewhere"]["failure"][0]
    assert np.all(out["clean"]["finger_distance"][0][[h.fingers.index("thumb"), h.fingers.index("index")]] <= 0.001)
    # at the grasp as given, before any step: the analytic clearance of each finger to the far face's slab
    c, hh = slab[int(np.argmax(clear))]
    gd = out["functional_elsewhere"]["grasp_finger_distance"][0]
    for f, finger in enumerate(h.fingers):
        links = {i for i, l in enumerate(h.links) if l.name.startswith(finger)}
        # the verifier measures the distal and middle links' primitives, sampled region points: a bound, not equality
        assert gd[f] >= hand_box_clearance(h, rp[0], rq[0], q[0], links, c, hh) - 1e-3, finger
    assert np.all(gd[[h.fingers.index("thumb"), h.fingers.index("index")]] > 0.005)
    assert not out["functional_elsewhere"]["functional_at_grasp"][0]
    # no functional region: NaN distances, and the check passes (as ``functional`` does)
    none = Verifier(h, exported[("inspire", "usd")], bar[1], bar_asset(None), 1, cfg, device).run(rp[:1], rq[:1], q[:1])
    assert np.isnan(none["grasp_finger_distance"]).all() and none["functional_at_grasp"][0] and none["functional"][0]
    # the hand pushed 1 cm into the bar: judged by default (2 mm), reported only with max_penetration=None
    deep = rp[:1] + np.array([[0.0, -0.01, 0.0]])
    strict = Verifier(h, exported[("inspire", "usd")], bar[1], cases["clean"], 1, cfg, device).run(deep, rq[:1], q[:1])
    assert strict["penetration"][0] > 0.005 and not strict["success"][0] and "penetration" in strict["failure"][0]
    lenient = Verifier(h, exported[("inspire", "usd")], bar[1], cases["clean"], 1, VerifyConfig(**SHORT, max_penetration=None),
                       device).run(deep, rq[:1], q[:1])
    assert "penetration" not in lenient["failure"][0]
    assert_same_results(lenient, strict, on_cpu, keys=("penetration",))
    # the hand's own depth in the bar counts (analytic box oracle over the primitives' cores)
    assert strict["penetration"][0] >= -hand_box_clearance(h, deep[0], rq[0], q[0]) - 5e-4


GPU_ATOL = {"rotation": 0.05}  # degrees; the other float results are metres: 0.1 mm


def assert_same_results(a, b, on_cpu, keys=None, cpu_atol=0.0):
    """Results of the same grasps from two runs: bit for bit on the CPU (``cpu_atol`` 0). On a GPU
    the simulation's atomic adds sum in another order from run to run (floating-point addition is
    not associative), so the numbers agree to that round-off, grown over the steps; the judgements
    (flags, failure reasons) are the same."""
    for k in keys or a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if not np.issubdtype(x.dtype, np.floating) or (on_cpu and cpu_atol == 0):
            np.testing.assert_array_equal(x, y, err_msg=k)
        elif on_cpu:
            np.testing.assert_allclose(x, y, rtol=0, atol=cpu_atol, err_msg=k)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-3, atol=GPU_ATOL.get(k, 1e-4), err_msg=k)


def _grasp_file(path, h, object_usd, rp, rq, q):
    n = len(q)
    meta = {"hand": h.name, "hand_source": "builtin", "actuated": list(h.actuated), "joints": h.joint_names,
            "fingers": list(h.fingers), "terms": [], "objects": [{"name": "bar", "path": object_usd}]}
    f = len(h.fingers)
    arrays = dict(root_pos=rp, root_quat=rq, q=q, q_full=h.full_q(q), object_index=np.zeros(n, np.int32),
                  hand_point=np.zeros((n, f), np.int32), object_candidate=np.full((n, f), -1, np.int32),
                  terms=np.zeros((n, 0)), energy=np.zeros(n), energy_initial=np.zeros(n),
                  contact_distance=np.zeros((n, f)), target_distance=np.zeros((n, f)), penetration=np.zeros(n))
    save_grasps(str(path), meta, arrays)
    return str(path)


def _cli(*args, code=0):
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    assert r.exit_code == code, r.output
    return r


def test_fewer_worlds_than_grasps_run_them_in_turn_with_the_same_results(hands, bar, tmp_path, device, on_cpu):
    """``verify.worlds``: a model of two worlds runs three grasps, the third taking the world the opened hand's
    grasp leaves after failing a push while the held one is still being pushed in the other world (blocks of
    equal closing and push steps, each world at its own phase); every number as with a world per grasp."""
    from cordex_warp.verify import load_results, world_objects

    assert world_objects([0, 0, 0, 1, 1, 2], 3).tolist() == [0, 1, 2]  # at least one world per object
    assert world_objects([0] * 10 + [1] * 2, 4).tolist() == [0, 0, 0, 1]  # in proportion to the grasps
    assert world_objects([0, 0, 1], 10).tolist() == [0, 0, 1]  # at most one per grasp
    h = hands["inspire"]
    gp = _grasp_file(tmp_path / "g.npz", h, bar[1], *_variants(h))
    steps = ["--close-steps", 40, "--push-steps", 40, "--device", device]
    _cli("verify", gp, "--out", tmp_path / "each.npz", *steps)
    _cli("verify", gp, "--out", tmp_path / "two.npz", *steps, "--worlds", 2)
    (_, a), (mb, b) = load_results(str(tmp_path / "each.npz")), load_results(str(tmp_path / "two.npz"))
    assert mb["protocol"]["worlds"] == 2 and a["pushed"][0].all() and not a["pushed"][1:].all(axis=1).any()
    assert a["success"].tolist() == [True, False, False]
    assert_same_results(a, b, on_cpu)


def test_verify_job_resumes_after_a_kill_with_nothing_lost(hands, bar, tmp_path, device, on_cpu):
    from cordex_warp.verify import VerifyConfig, load_results, verify_grasp_set

    h = hands["inspire"]
    gp = _grasp_file(tmp_path / "g.npz", h, bar[1], *_variants(h))
    steps = ["--close-steps", SHORT["close_steps"], "--push-steps", SHORT["push_steps"]]
    full = json.loads(_cli("verify", gp, "--out", tmp_path / "full.npz", "--batch", 1, "--device", device, *steps,
                           "--json").stdout)
    assert full["grasps"] == 3 and full["success"] == 1 and full["stable"] == 1 and full["simulated"] == 3
    assert full["grasps_per_s"] > 0

    class Killed(Exception):
        pass

    class kill_after_first:  # a progress display that stops the job once the first batch is recorded
        def __init__(self, *args):
            pass

        def update(self, n):
            raise Killed

        def close(self):
            pass

    out = str(tmp_path / "res.npz")
    with pytest.raises(Killed):
        verify_grasp_set(gp, out, VerifyConfig(**SHORT), device=device, batch=1, progress=kill_after_first)
    assert not os.path.exists(out) and os.listdir(out + ".parts")  # only the finished batch is kept
    _cli("verify", gp, "--out", out, "--batch", 1, "--device", device, "--push-steps", 5, code=2)  # other settings
    s = json.loads(_cli("verify", gp, "--out", out, "--batch", 1, "--device", device, *steps, "--record", "1",
                        "--json").stdout)
    assert s["resumed"] == 1 and s["simulated"] == 2 and not os.path.exists(out + ".parts")
    ma, a = load_results(out)
    _, b = load_results(str(tmp_path / "full.npz"))
    assert_same_results(a, b, on_cpu)
    assert ma["protocol"]["close_steps"] == SHORT["close_steps"] and ma["directions"] == ["+x", "+y", "+z", "-x", "-y", "-z"]
    assert ma["protocol"]["max_penetration"] == 0.002  # judged by default, written into the results
    assert list(a["success"]) == [True, False, False] and a["failure"][1].startswith("unstable")
    # the per-grasp ejection flag is written, consistent with the displacements and the protocol's bound
    from cordex_warp.verify import ejection_bound, ejections

    cfg = VerifyConfig(**SHORT)
    assert a["ejected"].dtype == bool and a["ejected"].shape == (3,)
    np.testing.assert_array_equal(a["ejected"], ejections(a["displacement"], cfg, a["pushed"]).any(axis=1))
    np.testing.assert_allclose(ma["ejection_bound"], ejection_bound(cfg))
    assert s["ejected"] == full["ejected"] == int(a["ejected"].sum())
    np.testing.assert_allclose(full["ejection_bound_m"], ejection_bound(cfg))
    # the recording plays back in the viewer, with the object
    from cordex_warp.viewer import build_view

    rec = s["recordings"][0]
    with np.load(rec) as z:
        # the opened hand's grasp, recorded until it failed a push (verify.early_exit)
        pushes = int(a["pushed"][1].sum())
        assert 1 <= pushes < 6 and z["link_pose"].shape == (SHORT["close_steps"] + pushes * SHORT["push_steps"] + 1, h.num_links, 7)
        np.testing.assert_allclose(z["object_pose"][0], [0, 0, 0, 1, 0, 0, 0], atol=1e-5)  # starts in the grasp frame
        np.testing.assert_allclose(z["link_pose"][0, 0, :3], -PLACEMENT["inspire"][0], atol=1e-5)
    view = build_view(rec)
    assert any("recording/object" in str(c) for c in view.commands)
    # the viewer colours grasps by these results
    build_view(gp, results=out)
    # a negative --max-penetration reports the penetration without judging it
    lenient = str(tmp_path / "lenient.npz")
    _cli("verify", gp, "--out", lenient, "--batch", 3, "--device", device, *steps, "--max-penetration", -1)
    ml, c = load_results(lenient)
    assert ml["protocol"]["max_penetration"] is None
    assert_same_results(c, a, on_cpu, keys=("penetration",))


def test_verify_bad_inputs_fail_cleanly(hands, bar, tmp_path, device):
    h = hands["inspire"]
    rp, rq, q = _variants(h)
    gp = _grasp_file(tmp_path / "g.npz", h, bar[1], rp, rq, q)
    r = _cli("verify", gp, "--out", tmp_path / "r.npz", "--hand", "shadow", "--device", device, code=2)
    assert "inspire" in r.output
    with np.load(gp) as z:
        d = {k: z[k] for k in z.files}
    d["root_pos"] = d["root_pos"].copy()
    d["root_pos"][1, 0] = np.nan
    np.savez(tmp_path / "nan.npz", **d)
    assert "grasp 1" in _cli("verify", tmp_path / "nan.npz", "--out", tmp_path / "r.npz", "--device", device, code=2).output
    d["root_pos"][1, 0] = 0.0
    d["q"] = np.zeros((3, 22))
    np.savez(tmp_path / "joints.npz", **d)
    assert "joints" in _cli("verify", tmp_path / "joints.npz", "--out", tmp_path / "r.npz", "--device", device, code=2).output
    broken = tmp_path / "broken.usda"
    broken.write_text("#usda 1.0\n(this is not usd")
    bp = _grasp_file(tmp_path / "b.npz", h, str(broken), rp, rq, q)
    assert "broken.usda" in _cli("verify", bp, "--out", tmp_path / "r.npz", "--device", device, code=2).output
    assert "out of range" in _cli("verify", gp, "--out", tmp_path / "r.npz", "--record", "7", "--device", device, code=2).output
    r = _cli("verify", gp, "--out", tmp_path / "r.npz", "--mode", "parallel", "--worlds", 2, "--device", device, code=2)
    assert r.output.startswith("error: verify.worlds") and len(r.output.strip().splitlines()) == 1, r.output
    assert not os.path.exists(tmp_path / "r.npz")
    with pytest.raises(CordexError):
        from cordex_warp.verify import VerifyConfig

        VerifyConfig(directions=("+w",))


def test_push_reach_is_the_free_objects_reach_under_the_protocols_pushes():
    from cordex_warp.verify import DIRECTIONS, VerifyConfig, ejection_bound, push_reach

    # defaults: a = 0.5 N/kg, T = 100 x 0.01 s = 1 s; a T^2 / 2 = 0.25 m for one push from rest
    np.testing.assert_allclose(push_reach(VerifyConfig(mode="parallel")), [0.25] * 6)
    # in sequence the pushes add up: a (k T)^2 / 2 after k of them
    np.testing.assert_allclose(push_reach(VerifyConfig()), [0.25, 1.0, 2.25, 4.0, 6.25, 9.0])
    np.testing.assert_allclose(ejection_bound(VerifyConfig()), [0.5, 2.0, 4.5, 8.0, 12.5, 18.0])
    # 2 N/kg for 50 x 0.01 s, two pushes: 0.5 x 2 x 0.5^2 = 0.25 m, then 0.5 x 2 x 1.0^2 = 1 m
    cfg = VerifyConfig(force_scale=2.0, push_steps=50, directions=("+x", "-x"))
    np.testing.assert_allclose(push_reach(cfg), [0.25, 1.0])
    # never below the stability threshold: a weak push does not make every slip an ejection
    np.testing.assert_allclose(ejection_bound(VerifyConfig(force_scale=0.0)), [0.02] * 6)
    # the JSON form (a results file's protocol) gives the same; missing fields take the defaults
    np.testing.assert_allclose(push_reach(cfg.to_dict()), push_reach(cfg))
    np.testing.assert_allclose(push_reach({"mode": "parallel"}), [0.25] * 6)

    def free_object(directions, a=0.5, steps=100, dt=0.01):
        """Distance from the start after each push of a free object from rest (semi-implicit Euler, as the solver)."""
        x, v, out = np.zeros(3), np.zeros(3), []
        for d in directions:
            for _ in range(steps):
                v = v + a * dt * np.asarray(DIRECTIONS[d], float)
                x = x + dt * v
            out.append(np.linalg.norm(x))
        return np.array(out)

    # (semi-implicit Euler overshoots a t^2 / 2 by one step in the number of steps: 1 % here, 0.5 % with the solver's substeps)
    reach = push_reach(VerifyConfig())
    protocol = free_object(VerifyConfig().directions)
    assert protocol[0] == pytest.approx(0.25, rel=0.02) and np.all(protocol <= reach * 1.02)
    assert protocol[-1] == pytest.approx(1.5 * 3 ** 0.5, rel=0.02)  # the six pushes leave it (1.5, 1.5, 1.5) m away, at rest
    np.testing.assert_allclose(free_object(["+x"] * 6), reach, rtol=0.02)  # one direction throughout: the bound is reached


def _judged(disp, cfg):
    from cordex_warp.verify import judge

    n = len(disp)
    return judge(cfg, ("thumb", "index"), ("thumb", "index"), [False, False, True], np.asarray(disp, float),
                 np.zeros_like(disp), np.zeros(n), np.zeros((n, 2)), np.full(n, np.inf))


def test_ejected_grasps_are_flagged_failed_and_counted():
    from cordex_warp.verify import VerifyConfig, VerifyResults, describe_ejections, ejection_bound

    cfg = VerifyConfig()
    bound = ejection_bound(cfg)  # 0.5, 2, 4.5, 8, 12.5, 18 m after push 1..6
    rng = np.random.default_rng(0)
    disp = np.stack([
        rng.uniform(0, 0.01, 6),  # held
        [0.3, 0.9, 1.6, 2.0, 2.4, 2.6],  # slipped out and carried off by the pushes: unstable, not ejected
        [0.6, 1.0, 1.5, 2.0, 2.5, 3.0],  # 0.6 m after the first push: thrown
        [0.01, 0.01, 0.01, 0.01, 0.01, 40.0],  # 40 m after the last: thrown
        [0.01, np.nan, np.nan, np.nan, np.nan, np.nan],  # the simulation diverged
        bound * 0.99,  # just within reach everywhere
    ])
    r = _judged(disp, cfg)
    assert list(r["ejected"]) == [False, False, True, True, True, False]
    assert list(r["stable"]) == [True, False, False, False, False, False] and list(r["success"]) == list(r["stable"])
    assert r["failure"][0] == "" and r["failure"][1] == "unstable:+x,+y,+z,-x,-y,-z"
    assert r["failure"][2] == "unstable:+x,+y,+z,-x,-y,-z;ejected:+x"
    assert r["failure"][3] == "unstable:-z;ejected:-z" and r["failure"][4].endswith(";ejected:+y,+z,-x,-y,-z")
    assert "ejected" not in r["failure"][5]
    # parallel: every push starts from the closed grasp, so 0.6 m in any direction is too far
    p = _judged(disp[1:2], VerifyConfig(mode="parallel"))
    assert p["ejected"][0] and p["failure"][0].endswith("ejected:+y,+z,-x,-y,-z")
    # counted and described with the bound
    res = VerifyResults({}, {"grasp_index": np.arange(len(disp)), **r})
    assert res.counts()["ejected"] == 3
    assert describe_ejections(3, bound) == ("3 grasps ejected the object (moved > 0.50 m after the first push, up to 18.00 m after "
                                            "the last, farther than the pushes can move a free object: a contact blow-up, not a slip)")
    assert "(moved > 0.50 m, farther" in describe_ejections(1, ejection_bound(VerifyConfig(mode="parallel")))


def test_results_files_keep_ejected_and_older_ones_derive_it(tmp_path):
    from cordex_warp.verify import FORMAT, RESULT_ARRAYS, VerifyConfig, VerifyResults, ejection_bound

    cfg = VerifyConfig(mode="parallel", force_scale=2.0)  # a push reaches 1 m: ejected beyond 2 m
    disp = np.array([[0.001] * 6, [0.5] * 6, [1.5] * 6, [0.001] * 5 + [2.5]])
    r = _judged(disp, cfg)
    assert list(r["ejected"]) == [False, False, False, True]
    meta = {"format": FORMAT, "version": 2, "protocol": cfg.to_dict(), "directions": list(cfg.directions),
            "ejection_bound": ejection_bound(cfg).tolist()}
    arrays = {"grasp_index": np.arange(4), **r}
    VerifyResults(meta, arrays).save(str(tmp_path / "v2.npz"))
    back = VerifyResults.load(str(tmp_path / "v2.npz"))
    np.testing.assert_array_equal(back.arrays["ejected"], r["ejected"])
    assert back.arrays["failure"][3] == "unstable:-z;ejected:-z"
    # a version 1 file (no "ejected"): derived from its displacements under its recorded protocol
    old = {k: v for k, v in arrays.items() if k != "ejected"}
    np.savez(tmp_path / "v1.npz", meta=np.array(json.dumps(dict(meta, version=1))), **old)
    v1 = VerifyResults.load(str(tmp_path / "v1.npz"))
    np.testing.assert_array_equal(v1.arrays["ejected"], r["ejected"])
    assert set(v1.arrays) == set(RESULT_ARRAYS) and v1.counts()["ejected"] == 1
    # under the default protocol (sequence, 0.5 N/kg) 2.5 m after the last push is within reach, 1.5 m after the first is not
    np.savez(tmp_path / "v1_default.npz", meta=np.array(json.dumps(dict(meta, version=1, protocol=VerifyConfig().to_dict()))), **old)
    assert list(VerifyResults.load(str(tmp_path / "v1_default.npz")).arrays["ejected"]) == [False, False, True, False]
    # ... whose protocol must fit its displacements
    five = dict(meta, version=1, protocol=dict(cfg.to_dict(), directions=["+x", "+y", "+z", "-x", "-y"]))
    np.savez(tmp_path / "v1_five.npz", meta=np.array(json.dumps(five)), **old)
    with pytest.raises(CordexError, match="v1_five"):
        VerifyResults.load(str(tmp_path / "v1_five.npz"))
    # a version 2 file without it is broken
    np.savez(tmp_path / "v2_missing.npz", meta=np.array(json.dumps(meta)), **old)
    with pytest.raises(CordexError, match="ejected"):
        VerifyResults.load(str(tmp_path / "v2_missing.npz"))
    # version 3 keeps the second opinion (version 2 files read as not asked); without it a version 3 file is broken
    assert set(back.arrays["second_opinion"].tolist()) == {-1}
    arrays["second_opinion"] = np.array([1, 0, -1, -1], np.int8)
    VerifyResults(dict(meta, version=3), arrays).save(str(tmp_path / "v3.npz"))
    v3 = VerifyResults.load(str(tmp_path / "v3.npz"))
    assert v3.arrays["second_opinion"].tolist() == [1, 0, -1, -1] and v3.counts()["second_opinion_rejected"] == 1
    no_opinion = {k: v for k, v in arrays.items() if k != "second_opinion"}
    np.savez(tmp_path / "v3_missing.npz", meta=np.array(json.dumps(dict(meta, version=3))), **no_opinion)
    with pytest.raises(CordexError, match="second_opinion"):
        VerifyResults.load(str(tmp_path / "v3_missing.npz"))


def test_verify_command_names_the_ejection_bound(tmp_path, monkeypatch):
    import cordex_warp.verify as verify

    summary = {"grasps": 4, "success": 1, "stable": 1, "functional": 4, "avoid_contact": 0, "grasps_per_s": 9.0,
               "device": "cpu", "ejected": 2, "ejection_bound_m": [0.5, 2.0, 4.5, 8.0, 12.5, 18.0], "resumed": 0,
               "recordings": []}
    monkeypatch.setattr(verify, "verify_grasp_set", lambda *a, **k: summary)  # the command's report only, no simulation
    (tmp_path / "g.npz").write_bytes(b"")
    out = _cli("verify", tmp_path / "g.npz", "--out", tmp_path / "r.npz", "--device", "cpu").output
    assert ("2 grasps ejected the object (moved > 0.50 m after the first push, up to 18.00 m after the last, farther than "
            "the pushes can move a free object: a contact blow-up, not a slip)") in out
    s = json.loads(_cli("verify", tmp_path / "g.npz", "--out", tmp_path / "r.npz", "--device", "cpu", "--json").stdout)
    assert s["ejected"] == 2 and s["ejection_bound_m"][0] == 0.5


# ----------------------------------------------------------------------------------- batches that span objects
def box_asset(name, half, density, functional="all", avoid=None, fingers=("thumb", "index"), pieces=1):
    """A box of half extents ``half`` (regions as :func:`bar_asset`), its collision in ``pieces`` convex pieces along x."""
    half = np.asarray(half, float)
    m = trimesh.creation.box(2 * half)
    n = np.asarray(m.face_normals)

    def faces(spec):
        if isinstance(spec, str):
            return np.arange(len(m.faces))
        return np.nonzero(n @ np.asarray(spec, float) > 0.9)[0]

    regions = {} if functional is None else {"functional_grip": faces(functional)}
    if avoid is not None:
        regions["avoid_part"] = faces(avoid)
    w = 2 * half[0] / pieces
    parts = [np.asarray(trimesh.creation.box([w, 2 * half[1], 2 * half[2]]).vertices) + [-half[0] + (k + 0.5) * w, 0, 0]
             for k in range(pieces)]
    a = ObjectAsset(name, "test", np.asarray(m.vertices), np.asarray(m.faces), np.full((len(m.faces), 3), 0.6), regions, parts,
                    fingers)
    return a.compute_mass_properties(density)


@pytest.fixture(scope="module")
def three_objects(tmp_path_factory, hands):
    """Three objects the bar grasps fit, each unlike the others: the bar; a longer bar three times as dense in two
    collision pieces, its functional region at the end away from the hand and its avoidance region where the index
    finger rests; the bar at half the density, only the thumb designated. [(path, asset)]"""
    h = hands["inspire"]
    rp, rq, q = _variants(h)
    normals = np.vstack([np.eye(3), -np.eye(3)])
    slab = [(nn * HALF, np.where(nn != 0, 1e-4, HALF)) for nn in normals]
    index_links = {i for i, l in enumerate(h.links) if l.name.startswith("index")}
    far_end = normals[int(np.argmax([hand_box_clearance(h, rp[0], rq[0], q[0], None, c, hh) for c, hh in slab]))]
    touched = normals[int(np.argmin([hand_box_clearance(h, rp[0], rq[0], q[0], index_links, c, hh) for c, hh in slab]))]
    d = tmp_path_factory.mktemp("three")
    assets = [box_asset("bar", HALF, 500.0),
              box_asset("long_bar", [0.065, HALF[1], HALF[2]], 1500.0, functional=far_end, avoid=touched, pieces=2),
              box_asset("light_bar", HALF, 250.0, fingers=("thumb",))]
    out = []
    for a in assets:
        p = str(d / f"{a.name}.usda")
        write_object_usd(a, p)
        out.append((p, a))
    return out


RESULT_KEYS = ("success", "stable", "functional", "avoid_contact", "ejected", "failure", "displacement", "rotation",
               "penetration", "finger_distance", "avoid_distance")


@pytest.mark.parametrize("mode", ["sequence", "parallel"])
def test_mixed_batches_give_each_grasp_its_single_object_results(hands, exported, three_objects, mode, device, on_cpu):
    """The oracle of mixed batches: the same grasps verified one object per batch and in one batch whose
    worlds hold different objects (interleaved, and a shorter padded batch) give the same results, bit for
    bit on the CPU; and each world's object is its own (regions, designated fingers, mass, collision pieces)."""
    from cordex_warp.verify import MixedVerifier, Verifier, VerifyConfig

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    grasps = [0, 1]  # the closed grasp, the opened hand
    cfg = VerifyConfig(**SHORT, mode=mode)
    single = [Verifier(h, exported[("inspire", "usd")], p, a, 2, cfg, device).run(rp[grasps], rq[grasps], q[grasps])
              for p, a in three_objects]
    order = [(1, 0), (0, 1), (2, 0), (0, 0), (2, 1), (1, 1)]  # (object, grasp), objects interleaved
    pick = [grasps[g] for _, g in order]
    v = MixedVerifier(h, exported[("inspire", "usd")], three_objects, [o for o, _ in order], cfg, device)
    mixed = v.run(rp[pick], rq[pick], q[pick])
    padded = v.run(rp[pick[:4]], rq[pick[:4]], q[pick[:4]])
    assert len(padded["success"]) == 4
    for j, (o, g) in enumerate(order):
        want = {k: single[o][k][g] for k in RESULT_KEYS}
        assert_same_results({k: mixed[k][j] for k in RESULT_KEYS}, want, on_cpu)
        if j < 4:
            assert_same_results({k: padded[k][j] for k in RESULT_KEYS}, want, on_cpu)
    # each world holds its grasp's object: its mass (the push is force_scale x it), its regions and fingers
    masses = np.array([a.mass for _, a in three_objects])
    np.testing.assert_allclose(v.world_mass, np.repeat(masses[[o for o, _ in order]], v.rep), rtol=1e-6)
    bar, long_bar, light = single
    assert bar["success"][0] and bar["functional"][0] and not bar["avoid_contact"][0]
    assert not long_bar["functional"][0] and long_bar["avoid_contact"][0] and not long_bar["success"][0]
    assert light["functional"][0] and "index" not in light["failure"][1]  # the thumb alone is designated
    if mode == "sequence":  # (in parallel the short pushes move a free object less than the threshold)
        assert not any(r["stable"][1] for r in single)  # the opened hand holds none


def _grasp_set_file(path, h, objects, rp, rq, q, object_index):
    n = len(q)
    meta = {"hand": h.name, "hand_source": "builtin", "actuated": list(h.actuated), "joints": h.joint_names,
            "fingers": list(h.fingers), "terms": [], "objects": [{"id": a.name, "name": a.name, "path": p} for p, a in objects]}
    f = len(h.fingers)
    arrays = dict(root_pos=rp, root_quat=rq, q=q, q_full=h.full_q(q), object_index=np.asarray(object_index, np.int32),
                  hand_point=np.zeros((n, f), np.int32), object_candidate=np.full((n, f), -1, np.int32),
                  terms=np.zeros((n, 0)), energy=np.zeros(n), energy_initial=np.zeros(n),
                  contact_distance=np.zeros((n, f)), target_distance=np.zeros((n, f)), penetration=np.zeros(n))
    save_grasps(str(path), meta, arrays)
    return str(path)


def test_verify_job_batches_span_objects_and_resumes_with_the_same_results(hands, three_objects, tmp_path, device, on_cpu):
    """``cordex verify`` of a grasp set on three objects: batches of one grasp, of three (spanning objects, one object's
    grasps in two batches) and of all six give the same results file arrays; killed after its first mixed batch, a
    run resumes to the same."""
    from cordex_warp.verify import VerifyConfig, load_results, verify_grasp_set

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    pick = [0, 1, 0, 2, 1, 0]
    gp = _grasp_set_file(tmp_path / "g.npz", h, three_objects, rp[pick], rq[pick], q[pick], [2, 0, 1, 0, 1, 2])
    cfg = VerifyConfig(**SHORT)
    out = {}
    for b in (1, 3, 6):
        s = verify_grasp_set(gp, str(tmp_path / f"b{b}.npz"), cfg, device=device, batch=b)
        assert s["batches"] == -(-6 // b) and s["grasps"] == 6 and s["simulated"] == 6 and s["worlds"] == b
        out[b] = load_results(str(tmp_path / f"b{b}.npz"))
    # all six in one batch on a world per object, each world running its object's two grasps in turn
    import dataclasses

    s = verify_grasp_set(gp, str(tmp_path / "w3.npz"), dataclasses.replace(cfg, worlds=3), device=device, batch=6)
    assert s["batches"] == 1 and s["simulated"] == 6 and s["worlds"] == 3
    out["w3"] = load_results(str(tmp_path / "w3.npz"))
    for b in (3, 6, "w3"):
        assert_same_results({k: out[b][1][k] for k in RESULT_KEYS}, {k: out[1][1][k] for k in RESULT_KEYS}, on_cpu)
        assert [o["designated_fingers"] for o in out[b][0]["objects"]] == [["thumb", "index"], ["thumb", "index"], ["thumb"]]
    np.testing.assert_array_equal(out[3][1]["grasp_index"], np.arange(6))
    assert out[3][1]["failure"].dtype == out[1][1]["failure"].dtype  # as wide whatever the batches

    class Killed(Exception):
        pass

    class kill_after_first:
        def __init__(self, *args):
            pass

        def update(self, n):
            raise Killed

        def close(self):
            pass

    res = str(tmp_path / "killed.npz")
    with pytest.raises(Killed):
        verify_grasp_set(gp, res, cfg, device=device, batch=3, progress=kill_after_first)
    s = verify_grasp_set(gp, res, cfg, device=device, batch=3)
    assert s["resumed"] == 3 and s["simulated"] == 3
    _, a = load_results(res)
    assert_same_results({k: a[k] for k in RESULT_KEYS}, {k: out[3][1][k] for k in RESULT_KEYS}, on_cpu)


def test_the_verify_job_gives_mujoco_warp_contacts_one_object_per_batch(hands, exported, three_objects, tmp_path, device, on_cpu):
    """With ``verify.backend=mujoco_warp`` a grasp set spanning objects is verified one object per batch,
    each grasp as the single-object verifier judges it."""
    from cordex_warp.verify import Verifier, VerifyConfig, load_results, verify_grasp_set

    h = hands["inspire"]
    rp, rq, q = _variants(h)
    pick, objs = [0, 1, 0, 2], [1, 0, 0, 1]
    gp = _grasp_set_file(tmp_path / "g.npz", h, three_objects, rp[pick], rq[pick], q[pick], objs)
    cfg = VerifyConfig(**SHORT, backend="mujoco_warp")
    s = verify_grasp_set(gp, str(tmp_path / "r.npz"), cfg, device=device, batch=4)
    assert s["grasps"] == 4
    _, got = load_results(str(tmp_path / "r.npz"))
    for o in (0, 1):
        mine = [i for i, x in enumerate(objs) if x == o]
        p, a = three_objects[o]
        want = Verifier(h, exported[("inspire", "usd")], p, a, len(mine), cfg, device).run(rp[pick][mine], rq[pick][mine], q[pick][mine])
        assert got["stable"][mine].tolist() == want["stable"].tolist() and got["failure"][mine].tolist() == want["failure"].tolist()
        np.testing.assert_allclose(got["displacement"][mine], want["displacement"], atol=1e-6 if on_cpu else 1e-3)


def test_verify_shards_pack_whole_objects_into_batches():
    from cordex_warp.verify import pack_sets, verify_shards

    assert pack_sets([4] * 5, 8) == [[0, 1], [2, 3], [4]]
    assert pack_sets([4] * 5, 4) == [[0], [1], [2], [3], [4]]  # one object a batch: the per-object layout
    assert pack_sets([3, 10, 2, 2, 5], 6) == [[0], [1], [2, 3], [4]]  # too big for a batch: alone
    sets = [{"grasps": f"grasps/inspire/o{i}.npz", "indices": [0, 1, 2, 3], "objects": {f"o{i}": f"objects/o{i}.usda"},
             "output": f"verify/inspire/o{i}.npz"} for i in range(3)]
    shards = verify_shards(sets, 8, key_prefix="inspire/", hand="inspire", hand_usd="hands/inspire.usda")
    assert [s.key for s in shards] == ["inspire/00000", "inspire/00001"] and [s.size for s in shards] == [8, 4]
    assert shards[0].outputs == ("verify/inspire/o0.npz", "verify/inspire/o1.npz")
    assert set(shards[0].inputs) == {"grasps/inspire/o0.npz", "objects/o0.usda", "grasps/inspire/o1.npz", "objects/o1.usda",
                                     "hands/inspire.usda"}


def test_region_samples_are_the_geometry_modules_samples(bar):
    """The fast farthest-point step picks what the plain greedy loop over ``np.linalg.norm`` picks
    (ties too), and verify's region samples are ``geometry.surface_samples``'s."""
    from cordex_warp.geometry import farthest_point_sampling, surface_samples
    from cordex_warp.objects import generate_object
    from cordex_warp.verify import SET_AVOID, SET_FUNCTIONAL, _region_samples

    def plain(points, n, start):
        idx = [start]
        d = np.linalg.norm(points - points[start], axis=1)
        for _ in range(1, n):
            idx.append(int(np.argmax(d)))
            d = np.minimum(d, np.linalg.norm(points - points[idx[-1]], axis=1))
        return np.array(idx)

    rng = np.random.default_rng(0)
    for pts in (rng.normal(size=(500, 3)), rng.integers(0, 3, size=(300, 3)).astype(float)):  # ties too
        np.testing.assert_array_equal(farthest_point_sampling(pts, 64, 3), plain(pts, 64, 3))
    for a in (box_asset("x", HALF, 500.0, functional=[1, 0, 0], avoid=[-1, 0, 0]), generate_object("drill", 0, 0)):
        pos, sets = _region_samples(a, 256, 5)
        for k, mask in ((SET_FUNCTIONAL, a.region_mask("functional")), (SET_AVOID, a.region_mask("avoid")), (2, None)):
            want, _, _ = surface_samples(a.vertices, a.faces, 256, 5 + k, oversample=4, face_mask=mask)
            np.testing.assert_array_equal(pos[sets == k], want)


def test_toward_object_closes_each_joint_the_way_that_brings_the_hand_onto_the_object(hands, exported, bar, device):
    """``closing=toward_object`` (D(R,O)'s controller): on the bar grasp every Inspire joint the hand annotates
    as closing closes the annotated way (towards the bar's centre), and the four fingers the other way for a
    centre far behind the hand; the Shadow's proximal and middle flexion joints close towards the bar as
    annotated. The start and target then run to each joint's limits."""
    from cordex_warp.verify import VerifyConfig, closing_ends, closing_sense

    h = hands["inspire"]
    rp, rq, q = closing_grasp(h)
    closing = np.nonzero(h.close_direction)[0]
    front = closing_sense(h, rp[None], rq[None], q[None], np.zeros((1, 3)))[0]
    np.testing.assert_array_equal(front[closing], np.sign(h.close_direction[closing]))
    behind = closing_sense(h, rp[None], rq[None], q[None], np.array([[0.0, 0.35, 0.0]]))[0]  # 30 cm behind the palm
    fingers = [h.actuated.index(j) for j in h.actuated if not j.startswith("thumb")]
    assert len(fingers) == 4 and np.all(behind[fingers] == -1)
    lo, step = closing_ends(h, VerifyConfig(closing="toward_object"), rp[None], rq[None], q[None], np.zeros((1, 3)))
    np.testing.assert_array_equal(lo[0, closing], h.lower[closing])
    np.testing.assert_allclose(q[closing] + step[0, closing], h.upper[closing])
    # the default: the closing joints from the open pose (and as far past the grasp), the others stay
    lo, step = closing_ends(h, VerifyConfig(), rp[None], rq[None], q[None], np.zeros((1, 3)))
    still = np.nonzero(h.close_direction == 0)[0]
    np.testing.assert_array_equal(lo[0, closing], h.open_pose[closing])
    np.testing.assert_allclose(step[0, closing], q[closing] - h.open_pose[closing])
    np.testing.assert_array_equal(lo[0, still], q[still])
    assert np.all(step[0, still] == 0)

    s = hands["shadow"]
    rp, rq, q = closing_grasp(s)
    front = closing_sense(s, rp[None], rq[None], q[None], np.zeros((1, 3)))[0]
    flex = [s.actuated.index(f"{f}J{k}") for f in ("FF", "MF", "RF", "LF") for k in (2, 1)]
    np.testing.assert_array_equal(front[flex], np.sign(s.close_direction[flex]))
    # in the verifier (a batch shorter than the model: a padding world too) the drives aim at those targets, each
    # world's sense taken towards its own object's centre of mass; the two controllers aim differently
    from cordex_warp.verify import Verifier

    rp, rq, q = _variants(h)
    com = np.repeat(bar[0].center_of_mass[None], 3, 0)
    targets = []
    for closing in ("toward_object", "open_pose"):
        v = Verifier(h, exported[("inspire", "usd")], bar[1], bar[0], 4, VerifyConfig(**SHORT, closing=closing), device)
        r = v.run(rp, rq, q)
        assert len(r["success"]) == 3 and not r["success"][1:].any()  # the opened and moved-away controls still fail
        _, step = closing_ends(h, v.cfg, rp, rq, q, com)
        want = h.full_q(np.clip(q + v.cfg.squeeze_fraction * step, h.lower, h.upper))
        got = v.control.joint_target_q.numpy().reshape(4, -1)[:3, v.tables.joint_coord]
        np.testing.assert_allclose(got, want, atol=1e-6)
        targets.append(want)
    assert np.abs(targets[0] - targets[1]).max() > 0.05
    with pytest.raises(CordexError, match="open_clearance"):
        VerifyConfig(closing="toward_object", open_clearance=0.0005)
    with pytest.raises(CordexError, match="second_opinion"):
        VerifyConfig(backend="mujoco_cpu", second_opinion=True)


def test_an_object_whose_designated_finger_the_hand_lacks_is_refused(hands, bar):
    """A three-finger hand and a bar to be held by thumb and ring: the functional check could not test the ring,
    so the batch is refused naming the object file and the finger, before any model is built."""
    import copy

    from cordex_warp.verify import MixedVerifier

    h = copy.copy(hands["inspire"])
    h.fingers = ("thumb", "index", "middle")
    a, p = bar
    ring = copy.copy(a)
    ring.designated_fingers = ("thumb", "ring")
    with pytest.raises(CordexError, match=r"bar\.usda.*ring.*not fingers of hand 'inspire'"):
        MixedVerifier(h, "unused.usda", [(p, ring)], [0])
