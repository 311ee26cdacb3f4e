"""Hands: built-in models, batched FK (Warp) against independent oracles, exports, imports."""

import json
import math

import numpy as np
import pytest
import warp as wp
from conftest import random_grasps

from cordex_warp.errors import CordexError
from cordex_warp.hands import export_hand, load_hand
from cordex_warp.kernels.fk import FKData, HandArrays, fk, forward_kinematics
from cordex_warp.transforms import quat_to_mat

REFERENCE_TIP = {"shadow": 0.195, "inspire": 0.186}  # palm to middle fingertip, shared/REFERENCE.md


def test_builtin_dof_joints_and_limits(hands):
    s, i = hands["shadow"], hands["inspire"]
    assert (s.dof, len(s.joints)) == (22, 22)
    assert (i.dof, len(i.joints)) == (6, 12)
    lim = {j.name: (j.lower, j.upper) for j in s.joints}
    assert lim["FFJ3"] == pytest.approx((-0.349, 0.349))
    assert lim["FFJ2"] == pytest.approx((0.0, 1.571))
    assert lim["LFJ4"] == pytest.approx((0.0, 0.785))
    assert lim["THJ4"] == pytest.approx((-1.047, 1.047))
    assert lim["THJ0"] == pytest.approx((-1.571, 0.0))
    lim = {j.name: (j.lower, j.upper) for j in i.joints}
    assert lim["thumb_yaw_joint"] == pytest.approx((0.0, 1.30))
    assert lim["thumb_pitch_joint"] == pytest.approx((0.0, 0.68))
    assert lim["index_proximal_joint"] == pytest.approx((0.0, 1.62))
    assert sum(j.mimic is not None for j in i.joints) == 6
    for h in hands.values():
        assert h.fingers == ("thumb", "index", "middle", "ring", "little")


@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_palm_to_middle_fingertip_length(hands, name, device):
    h = hands[name]
    res = fk(h, np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, h.dof)), device=device)
    tip = res["points"][0, h.point_slices["fingertip"]][h.fingers.index("middle")]
    assert np.linalg.norm(tip) == pytest.approx(REFERENCE_TIP[name], rel=0.05)


@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_warp_fk_matches_numpy_reference(hands, name, rng, device):
    h = hands[name]
    rp, rq, q = random_grasps(h, 64, rng)
    out = fk(h, rp, rq, q, device=device)
    R, P = h.fk_numpy(rp, rq, q)
    assert np.abs(out["link_pos"] - P).max() < 1e-5
    assert np.abs(quat_to_mat(out["link_quat"]) - R).max() < 1e-5
    x, n = h.points_numpy(rp, rq, q)
    assert np.abs(out["points"] - x).max() < 1e-5
    assert np.abs(out["normals"] - n).max() < 1e-5
    assert np.abs(out["q_full"] - h.full_q(q)).max() < 1e-6


def _newton_body_positions(path, fmt, hand, rp, rq, q):
    import newton

    b = newton.ModelBuilder()
    xf = wp.transform(wp.vec3(*rp), wp.quat(*rq[1:], rq[0]))
    {"usd": b.add_usd, "mjcf": b.add_mjcf, "urdf": b.add_urdf}[fmt](path, xform=xf, floating=False)
    m = b.finalize(device="cpu")
    jq = m.joint_q.numpy().copy()
    starts = m.joint_q_start.numpy()
    labels = [lbl.split("/")[-1] for lbl in m.joint_label]
    for j, v in zip(hand.joint_names, hand.full_q(q[None])[0]):
        jq[starts[labels.index(j)]] = v
    state = m.state()
    newton.eval_fk(m, wp.array(jq, dtype=float, device="cpu"), m.joint_qd, state)
    body = [lbl.split("/")[-1] for lbl in m.body_label]
    bq = state.body_q.numpy()
    return m, np.array([bq[body.index(l.name), :3] for l in hand.links])


@pytest.mark.parametrize("fmt", ["usd", "mjcf", "urdf"])
@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_fk_matches_newton_eval_fk(hands, exported, name, fmt, rng, device):
    h = hands[name]
    rp, rq, q = random_grasps(h, 3, rng)
    ours = fk(h, rp, rq, q, device=device)["link_pos"]
    for k in range(3):
        _, theirs = _newton_body_positions(exported[(name, fmt)], fmt, h, rp[k], rq[k], q[k])
        assert np.abs(theirs - ours[k]).max() < 1e-5


def test_newton_reads_mimic_couplings_from_usd(hands, exported):
    import newton

    h = hands["inspire"]
    b = newton.ModelBuilder()
    b.add_usd(exported[("inspire", "usd")], floating=False)
    m = b.finalize(device="cpu")
    labels = [lbl.split("/")[-1] for lbl in m.joint_label]
    leader = m.joint_mimic_joint.numpy()
    coeffs = m.joint_mimic_coeffs.numpy()
    for j in h.joints:
        k = labels.index(j.name)
        if j.mimic is None:
            assert leader[k] == -1
        else:
            assert labels[leader[k]] == j.mimic
            assert coeffs[k] == pytest.approx([j.offset, j.multiplier], abs=1e-6)


@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_fk_matches_pytorch_kinematics_on_exported_urdf(hands, exported, name, rng, device):
    import pytorch_kinematics as pk
    import torch

    h = hands[name]
    with open(exported[(name, "urdf")], "rb") as f:
        chain = pk.build_chain_from_urdf(f.read()).to(dtype=torch.float64)
    names = chain.get_joint_parameter_names()
    rp, rq, q = random_grasps(h, 16, rng)
    qf = h.full_q(q)
    th = torch.tensor(qf[:, [h.joint_names.index(n) for n in names]])
    frames = chain.forward_kinematics(th)
    ours = fk(h, rp, rq, q, device=device)["link_pos"]
    R = quat_to_mat(rq)
    for i, link in enumerate(h.links):
        local = frames[link.name].get_matrix().numpy()[:, :3, 3]
        world = np.einsum("nij,nj->ni", R, local) + rp
        assert np.abs(world - ours[:, i]).max() < 1e-5


@wp.kernel
def _weighted_sum(a: wp.array2d(dtype=wp.vec3), w: wp.array2d(dtype=wp.vec3), out: wp.array(dtype=float)):
    i, j = wp.tid()
    wp.atomic_add(out, 0, wp.dot(a[i, j], w[i, j]))


@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_fk_tape_gradients_match_finite_differences(hands, name, rng, device):
    h = hands[name]
    n = 3
    rp, rq, q = random_grasps(h, n, rng)
    m = HandArrays.from_model(h, device)
    d = FKData.zeros(m, n, requires_grad=True)
    d.root_pos.assign(rp.astype(np.float32))
    d.root_quat.assign(np.concatenate([rq[:, 1:], rq[:, :1]], 1).astype(np.float32))
    d.q.assign(q.astype(np.float32))
    w = rng.normal(size=(n, m.num_points, 3))
    loss = wp.zeros(1, dtype=float, requires_grad=True, device=device)
    tape = wp.Tape()
    with tape:
        forward_kinematics(m, d)
        w_arr = wp.array(w.astype(np.float32), dtype=wp.vec3, device=device)
        wp.launch(_weighted_sum, dim=(n, m.num_points), inputs=[d.point_pos, w_arr], outputs=[loss], device=device)
    tape.backward(loss)

    def energy(q_, rp_, rq_):
        return float((h.points_numpy(rp_, rq_, q_)[0] * w).sum())

    eps = 1e-6
    for arr, grad, perm in ((q, d.q.grad.numpy(), None), (rp, d.root_pos.grad.numpy(), None), (rq, d.root_quat.grad.numpy(), [1, 2, 3, 0])):
        fd = np.zeros_like(arr)
        for idx in np.ndindex(arr.shape):
            a, b = arr.copy(), arr.copy()
            a[idx] += eps
            b[idx] -= eps
            args = {id(q): (a, rp, rq), id(rp): (q, a, rq), id(rq): (q, rp, a)}[id(arr)]
            args_b = {id(q): (b, rp, rq), id(rp): (q, b, rq), id(rq): (q, rp, b)}[id(arr)]
            fd[idx] = (energy(*args) - energy(*args_b)) / (2 * eps)
        if perm:
            fd = fd[:, perm]
        assert np.abs(fd - grad).max() < 1e-3 * max(1.0, np.abs(fd).max())


def test_mimic_ratios_and_limits_honoured(hands, rng):
    h = hands["inspire"]
    q = h.random_q(200, rng)
    qf = h.full_q(q)
    names = h.joint_names
    for f, upper in (("index", 1.75), ("middle", 1.75), ("ring", 1.80), ("little", 1.87)):
        ratio = qf[:, names.index(f"{f}_distal_joint")] / np.maximum(qf[:, names.index(f"{f}_proximal_joint")], 1e-12)
        assert ratio == pytest.approx(upper / 1.62, rel=1e-9)
    assert qf[:, names.index("thumb_middle_joint")] == pytest.approx(qf[:, names.index("thumb_pitch_joint")])
    # actuated joints within their limits drive every mimic joint within its own limits
    assert np.all(qf >= h.full_lower - 1e-9) and np.all(qf <= h.full_upper + 1e-9)
    # clamp honours the limits
    wild = rng.normal(size=(10, h.dof)) * 5
    c = h.clamp(wild)
    assert np.all(c >= h.lower) and np.all(c <= h.upper)


@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_annotations_lie_on_the_collision_capsules(hands, name):
    h = hands[name]
    caps = {g.link: g for g in h.geoms if g.kind == "capsule"}
    c = h.contacts
    assert len(c) > 0
    for i in range(len(c)):
        g = caps[c.link[i]]
        local = g.pose.inverse().apply(c.pos[i])
        axis_pt = np.array([0, 0, np.clip(local[2], -g.size[1], g.size[1])])
        assert np.linalg.norm(local - axis_pt) == pytest.approx(g.size[0], abs=1e-9)
        assert np.linalg.norm(c.normal[i]) == pytest.approx(1.0)
        assert np.dot(c.normal[i], g.pose.R.T @ (c.pos[i] - g.pose.p) - axis_pt) > 0  # outward
    for fi in range(len(h.fingers)):
        assert set(c.segment[c.finger == fi]) == {0, 1}  # middle and distal links both carry candidates
    assert len(h.aux) > 0 and len(h.spheres) > 0 and np.all(h.spheres.radius >= 0)
    # the radius-0 keypoints lie on the palm box's palmar face and cover it, edges included
    palm = next(g for g in h.geoms if g.link == 0 and g.kind == "box")
    flat = h.spheres.radius == 0
    local = np.array([palm.pose.inverse().apply(p) for p in h.spheres.pos[flat]])
    assert flat.sum() >= 25 and np.all(h.spheres.link[flat] == 0)
    np.testing.assert_allclose(local[:, 1], -palm.size[1], atol=1e-9)
    for axis in (0, 2):
        assert local[:, axis].min() == pytest.approx(-palm.size[axis]) and local[:, axis].max() == pytest.approx(palm.size[axis])
        assert np.diff(np.unique(local[:, axis].round(9))).max() <= 0.0151
    assert len(h.self_collision_pairs) > 0


@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_pads_face_the_way_their_links_flex(hands, name):
    """A finger's contact candidates lie on the side its flexion moves them: from the open pose (fingers nearly
    straight) the joint of each middle and distal link is a closing one and pushes that link's pads into what they
    touch (the Shadow thumb's pads once faced the side its middle and distal joints flex, so closing them slid the
    thumb along the surface). Oracle: NumPy FK, a finite step of each joint."""
    h = hands[name]
    rp, rq = np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0, 0.0]])
    lead = {j.name: (j.mimic or j.name) for j in h.joints}  # a mimic joint is flexed by its leader
    q = h.clamp(h.open_pose[None])
    p0, n0 = h.points_numpy(rp, rq, q, "contact")
    for fi, finger in enumerate(h.fingers):
        for seg in (0, 1):
            sel = (h.contacts.finger == fi) & (h.contacts.segment == seg)
            link = int(h.contacts.link[sel][0])
            a = h.actuated.index(lead[h.links[link].joint])
            assert h.close_direction[a] != 0 and h.squeeze_joints[a], (finger, h.links[link].name)
            dq = np.zeros_like(q)
            dq[0, a] = 1e-4 * np.sign(h.close_direction[a])
            v = (h.points_numpy(rp, rq, q + dq, "contact")[0] - p0)[0, sel]
            cos = (v * n0[0, sel]).sum(1) / np.linalg.norm(v, axis=1)
            assert np.median(cos) > 0.5, (finger, h.links[link].name, np.round(cos, 2))


def test_the_squeeze_holds_the_joint_that_swings_the_thumb_across_the_palm(hands):
    """The Shadow's THJ3 closes the thumb into opposition, sideways to its pads: the verifier's squeeze opens and
    closes every other closing joint and holds it at the grasp's value; the Inspire's closing joints all press."""
    from cordex_warp.verify import VerifyConfig, closing_ends

    sh = hands["shadow"]
    assert [a for a, c, p in zip(sh.actuated, sh.close_direction, sh.squeeze_joints) if c and not p] == ["THJ3"]
    assert np.array_equal(hands["inspire"].squeeze_joints, hands["inspire"].close_direction != 0)
    q = sh.clamp((sh.lower + 0.7 * (sh.upper - sh.lower))[None])
    open_end, step = closing_ends(sh, VerifyConfig(), np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), q, np.zeros((1, 3)))
    for name in ("THJ3", "THJ4", "FFJ3"):  # held
        a = sh.actuated.index(name)
        assert open_end[0, a] == q[0, a] and step[0, a] == 0
    for name in ("THJ0", "THJ1", "FFJ0", "FFJ2"):  # opened towards the open pose, squeezed past the grasp
        a = sh.actuated.index(name)
        assert open_end[0, a] == sh.open_pose[a] and step[0, a] == q[0, a] - sh.open_pose[a] != 0


@pytest.mark.parametrize("fmt", ["usd", "urdf", "mjcf"])
@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_export_reload_roundtrip(hands, exported, name, fmt, rng):
    h = hands[name]
    h2 = load_hand(exported[(name, fmt)])
    assert sorted(h2.joint_names) == sorted(h.joint_names)
    assert h2.actuated == h.actuated
    j1, j2 = {j.name: j for j in h.joints}, {j.name: j for j in h2.joints}
    for n, j in j1.items():
        assert (j2[n].lower, j2[n].upper) == pytest.approx((j.lower, j.upper), abs=1e-6)
        assert j2[n].mimic == j.mimic
        assert j2[n].multiplier == pytest.approx(j.multiplier, abs=1e-6)
    rp, rq, q = random_grasps(h, 8, rng)
    _, P = h.fk_numpy(rp, rq, q)
    _, P2 = h2.fk_numpy(rp, rq, q)
    idx = [h2.link_index(l.name) for l in h.links]
    assert np.abs(P2[:, idx] - P).max() < 1e-6
    x, _ = h.points_numpy(rp, rq, q)
    x2, _ = h2.points_numpy(rp, rq, q)
    assert np.abs(x2 - x).max() < 1e-6
    assert h2.fingers == h.fingers
    np.testing.assert_allclose(h2.open_pose, h.open_pose)


TWO_FINGER_URDF = """<?xml version="1.0"?>
<robot name="gripper">
  <link name="base"><collision><geometry><box size="0.06 0.02 0.04"/></geometry></collision></link>
  <link name="a_mid"><collision><origin xyz="0 0 0.02"/><geometry><cylinder radius="0.008" length="0.04"/></geometry></collision></link>
  <link name="a_dist"><collision><origin xyz="0 0 0.015"/><geometry><cylinder radius="0.007" length="0.03"/></geometry></collision></link>
  <link name="b_mid"><collision><origin xyz="0 0 0.02"/><geometry><cylinder radius="0.008" length="0.04"/></geometry></collision></link>
  <link name="b_dist"><collision><origin xyz="0 0 0.015"/><geometry><cylinder radius="0.007" length="0.03"/></geometry></collision></link>
  <joint name="a1" type="revolute"><parent link="base"/><child link="a_mid"/><origin xyz="0.02 0 0.02" rpy="0 0 3.14159265"/><axis xyz="1 0 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="a2" type="revolute"><parent link="a_mid"/><child link="a_dist"/><origin xyz="0 0 0.04"/><axis xyz="1 0 0"/><limit lower="0" upper="1.2" effort="1" velocity="1"/><mimic joint="a1" multiplier="0.8" offset="0.1"/></joint>
  <joint name="b1" type="revolute"><parent link="base"/><child link="b_mid"/><origin xyz="-0.02 0 0.02"/><axis xyz="1 0 0"/><limit lower="0" upper="1.5" effort="1" velocity="1"/></joint>
  <joint name="b2" type="revolute"><parent link="b_mid"/><child link="b_dist"/><origin xyz="0 0 0.04"/><axis xyz="1 0 0"/><limit lower="0" upper="1.2" effort="1" velocity="1"/></joint>
</robot>
"""

TWO_FINGER_ANN = {
    "format": "cordex-hand-annotations", "version": 1, "name": "gripper",
    "fingers": {"thumb": {"middle": "a_mid", "distal": "a_dist", "tip": [0, -0.007, 0.03]},
                "index": {"middle": "b_mid", "distal": "b_dist", "tip": [0, -0.007, 0.03]}},
    "aux": [{"link": "base", "position": [0, -0.01, 0.0], "normal": [0, -1, 0]}],
    "close_direction": {"a1": 1.0, "b1": 1.0, "b2": 1.0},
}


def test_any_urdf_hand_loads_with_an_annotation_file(tmp_path, rng, device):
    urdf = tmp_path / "gripper.urdf"
    urdf.write_text(TWO_FINGER_URDF)
    (tmp_path / "gripper.cordex.json").write_text(json.dumps(TWO_FINGER_ANN))
    h = load_hand(str(urdf))
    assert h.dof == 3 and len(h.joints) == 4 and h.fingers == ("thumb", "index")
    a2 = [j for j in h.joints if j.name == "a2"][0]
    assert (a2.mimic, a2.multiplier, a2.offset) == ("a1", 0.8, 0.1)
    assert len(h.contacts) > 0 and set(h.contacts.finger) == {0, 1}
    # candidates sit on the cylinders' palmar surface (radius 8 mm / 7 mm from the link axis)
    for i in range(len(h.contacts)):
        r = 0.008 if h.links[h.contacts.link[i]].name.endswith("mid") else 0.007
        assert np.hypot(*h.contacts.pos[i, :2]) == pytest.approx(r, abs=1e-9)
    rp, rq, q = random_grasps(h, 8, rng)
    assert np.abs(fk(h, rp, rq, q, device=device)["points"] - h.points_numpy(rp, rq, q)[0]).max() < 1e-5
    # the same hand through MJCF (via MuJoCo's compiler) and back through USD gives the same FK
    export_hand(h, "mjcf", str(tmp_path / "g.xml"))
    export_hand(h, "usd", str(tmp_path / "g.usda"))
    for p in ("g.xml", "g.usda"):
        h2 = load_hand(str(tmp_path / p))
        idx = [h2.link_index(l.name) for l in h.links]
        assert np.abs(h2.fk_numpy(rp, rq, q)[1][:, idx] - h.fk_numpy(rp, rq, q)[1]).max() < 1e-6


def test_mjcf_body_with_two_joints_and_offset_joint(tmp_path, rng):
    xml = """<mujoco><compiler angle="degree"/><worldbody><body name="palm">
      <geom type="box" size="0.03 0.01 0.03"/>
      <body name="knuckle" pos="0 0 0.04"><joint name="abd" axis="0 1 0" range="-20 20" pos="0 0 0.005"/>
        <joint name="flex" axis="1 0 0" range="0 90"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.04" size="0.008"/>
        <body name="tip" pos="0 0 0.04"><joint name="dist" axis="1 0 0" range="0 80"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.025" size="0.007"/></body></body></body></worldbody></mujoco>"""
    p = tmp_path / "finger.xml"
    p.write_text(xml)
    ann = {"format": "cordex-hand-annotations", "version": 1,
           "fingers": {"index": {"middle": "knuckle", "distal": "tip", "tip": [0, -0.007, 0.025]}}}
    (tmp_path / "finger.cordex.json").write_text(json.dumps(ann))
    h = load_hand(str(p))
    assert h.dof == 3
    assert {j.name: j.upper for j in h.joints}["flex"] == pytest.approx(math.pi / 2)
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(p))
    d = mujoco.MjData(m)
    for _ in range(5):
        q = h.random_q(1, rng)
        d.qpos[:] = q[0][[h.actuated.index(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)) for j in range(m.njnt)]]
        mujoco.mj_kinematics(m, d)
        _, P = h.fk_numpy(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), q)
        for b in ("knuckle", "tip"):
            assert np.abs(P[0, h.link_index(b)] - d.xpos[m.body(b).id]).max() < 1e-9


def test_bad_hand_inputs(tmp_path, hands):
    h = hands["inspire"]
    with pytest.raises(CordexError, match="6 actuated joints"):
        h.full_q(np.zeros((2, 22)))
    with pytest.raises(CordexError, match="non-finite"):
        h.full_q(np.full((1, 6), np.nan))
    with pytest.raises(CordexError, match="not a built-in hand"):
        load_hand("no_such_hand")
    urdf = tmp_path / "g.urdf"
    urdf.write_text(TWO_FINGER_URDF)
    with pytest.raises(CordexError, match="annotation file"):
        load_hand(str(urdf))
    bad = dict(TWO_FINGER_ANN, fingers={"index": {"middle": "nope", "distal": "b_dist", "tip": [0, 0, 0.03]}})
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(CordexError, match="no link 'nope'"):
        load_hand(str(urdf), str(tmp_path / "bad.json"))
    (tmp_path / "broken.usda").write_text("#usda 1.0\n def Xform \"x\" { oops")
    with pytest.raises(CordexError, match="broken.usda"):
        load_hand(str(tmp_path / "broken.usda"))
    from pxr import Usd

    s = Usd.Stage.CreateNew(str(tmp_path / "empty.usda"))
    s.GetRootLayer().Save()
    with pytest.raises(CordexError, match="no default prim"):
        load_hand(str(tmp_path / "empty.usda"))


@pytest.mark.parametrize("name", ["shadow", "inspire"])
def test_torch_fk_for_training_matches_warp_and_is_differentiable(hands, name, rng, device):
    import torch

    from cordex_warp.training.kinematics import TorchHandFK, as_tensor

    h = hands[name]
    t = TorchHandFK(h, dtype=torch.float64)
    rp, rq, q = random_grasps(h, 8, rng)
    qt = as_tensor(q, t).requires_grad_(True)
    x, n = t.points(as_tensor(rp, t), as_tensor(rq, t), qt)
    ours = fk(h, rp, rq, q, device=device)
    assert np.abs(x.detach().numpy() - ours["points"]).max() < 1e-5
    assert np.abs(n.detach().numpy() - ours["normals"]).max() < 1e-5
    x[:, h.point_slices["fingertip"]].sum().backward()
    assert torch.isfinite(qt.grad).all() and qt.grad.abs().sum() > 0
