"""Adapt: energy kernels against the torch reference, finite differences, the optimiser, files, CLI."""

import json
import os

import numpy as np
import pytest
import torch
import trimesh
import warp as wp

from cordex_warp.adapt import AdaptConfig, Adapter, adapt_files
from cordex_warp.adapt_reference import TorchEnergy, TorchMesh
from cordex_warp.contacts import ContactSet, from_regions
from cordex_warp.errors import CordexError
from cordex_warp.geometry import ObjectBatch
from cordex_warp.grasps import load_grasps
from cordex_warp.kernels.losses import TERMS, energy_and_gradient, energy_data, forget_anchors, grasp_energy
from cordex_warp.kernels.proximity import primitive_core_point
from cordex_warp.objects import generate_object
from cordex_warp.objects.asset import ObjectAsset
from cordex_warp.scenes.object_usd import write_object_usd


def box_asset():
    m = trimesh.creation.box((0.05, 0.05, 0.12))
    func = np.nonzero(np.abs(m.face_normals[:, 0]) > 0.5)[0]
    a = ObjectAsset("box", "test", np.asarray(m.vertices), np.asarray(m.faces), np.full((len(m.faces), 3), 0.6),
                    {"functional_sides": func}, [np.asarray(m.vertices)], ("thumb", "index"))
    return a.compute_mass_properties(500.0)


def pinch_contacts():
    return ContactSet("box", {
        "thumb": {"position": np.array([[0.025, 0.0, 0.0]]), "normal": np.array([[1.0, 0, 0]]), "confidence": np.array([1.0])},
        "index": {"position": np.array([[-0.025, 0.0, 0.01], [-0.025, 0.0, -0.01]]), "normal": np.array([[-1.0, 0, 0]] * 2),
                  "confidence": np.array([0.5, 0.5])}})


@pytest.fixture(scope="module")
def drill():
    return generate_object("drill", 0, 0)


def _state(ad, n, shrink=0.85):
    obj, rp, rq, q, hs, osel = ad.initial_grasps(n)
    return obj, rp * shrink, rq, q, hs, osel  # pulled towards the object: every term is active


def _warp_terms(ad, obj, rp, rq, q, hs, osel):
    d = energy_data(ad.model, obj, rp, rq, q, hs, osel)
    energy_and_gradient(ad.model, d, wp.Tape(), wp.ones(len(obj), dtype=float, device=ad.device))
    return d.terms.numpy(), d.total.numpy(), d.fk.q.grad.numpy(), d.fk.root_pos.grad.numpy(), d.fk.root_quat.grad.numpy()


def _torch(ad):
    o = ad.objects
    return TorchEnergy(ad.hand, o.vertices, o.faces, o.samples.numpy(), ad.cand_host[0], ad.cand_host[1], ad.weights, ad.cfg.alpha,
                       cand_weight=ad.cand_weight, palm_weight=ad.cfg.fc_palm, fc_length=ad.cfg.fc_length,
                       pre_fraction=ad.cfg.pregrasp_fraction, touch_start=ad._cand_start_host, touch_idx=ad._cand_idx_host,
                       cand_scale=ad.cand_scale, squeeze_contact=ad.cfg.squeeze_contact, squeeze_floor=ad.cfg.squeeze_floor)


@pytest.mark.parametrize("name,designated_weight,prior_scale", [("inspire", 1.0, None), ("shadow", 1.0, None), ("inspire", 4.0, None),
                                                              ("shadow", 2.0, 0.01)])
def test_energy_and_gradients_match_torch_reference(hands, drill, name, designated_weight, prior_scale, device):
    spray = generate_object("spray_bottle", 0, 1)
    # with a robust scale, the drill's every finger gets a target (the fingers not designated: the robust prior)
    # (and with a designated weight: it weighs the designated fingers against the others with targets)
    every = bool(prior_scale) or designated_weight != 1
    drill_contacts = from_regions(drill, fingers=hands[name].fingers if every else None)
    ad = Adapter(hands[name], [drill, spray], [drill_contacts, from_regions(spray)], device,
                 AdaptConfig(num_samples=256, seed=3, designated_weight=designated_weight, prior_scale=prior_scale,
                             weights={"fc": 300.0, "pre": 3000.0, "touch": 1000.0, "sqz": 30.0}, fc_palm=1.5, squeeze_contact=0.02))
    assert ad.cand_weight.max() == designated_weight and ad.cand_weight.min() == 1.0
    # the designated fingers' prior stays quadratic
    assert (ad.cand_scale[ad.cand_weight == designated_weight] == 0).all() and ((ad.cand_scale > 0).any() == bool(prior_scale))
    obj, rp, rq, q, hs, osel = _state(ad, 3)
    # off the joint limits, where the limit term and the pre-grasp's clamp have kinks (no single gradient)
    q = np.clip(q, hands[name].lower + 1e-4, hands[name].upper - 1e-4)
    terms, total, gq, gp, gr = _warp_terms(ad, obj, rp, rq, q, hs, osel)
    ref = _torch(ad)
    T = lambda x: torch.tensor(np.asarray(x, np.float32), dtype=torch.float64)  # noqa: E731
    qt, pt, rt = T(q).requires_grad_(), T(rp).requires_grad_(), T(rq).requires_grad_()
    tt = ref.terms(pt, rt, qt, torch.tensor(obj), torch.tensor(hs, dtype=torch.long), torch.tensor(osel, dtype=torch.long))
    ref.total(tt).sum().backward()
    tt = tt.detach().numpy()
    assert (terms[:, TERMS.index("pen")] > 0).any() and (terms[:, TERMS.index("prior")] > 0).all()
    assert (terms[:, TERMS.index("fc")] > 0).all() and (terms[:, TERMS.index("pre")] > 0).any()
    touch = terms[:, TERMS.index("touch")] > 0  # the free fingers (on the drill, none when every finger has a target)
    assert touch[obj == 1].all() if every else touch.all()
    sqz = terms[:, TERMS.index("sqz")]  # the squeeze balance: in [0, 1] wherever a finger within 2 cm pushes
    assert (sqz > 0).all() and (sqz <= 1).all()
    scale = np.abs(tt).max(0) + 1e-9
    assert np.all(np.abs(terms - tt) <= 1e-4 * scale + 1e-7)
    np.testing.assert_allclose(total, ref.total(torch.tensor(tt)).numpy(), rtol=1e-4)
    for g, r in ((gq, qt.grad), (gp, pt.grad), (gr, rt.grad[:, [1, 2, 3, 0]])):
        r = r.numpy()
        assert np.linalg.norm(g - r) <= 1e-4 * np.linalg.norm(r) + 1e-6


@pytest.mark.parametrize("name,category", [("inspire", "drill"), ("shadow", "stapler")])
def test_anchored_inside_test_answers_as_querying_every_sphere(hands, name, category, device):
    # the keypoint spheres' inside test queries only where the bound from a sphere's last query leaves the answer
    # open; along a walk of optimiser-sized steps its answers and the energy must be those of a fresh evaluation
    # (every sphere queried), and most spheres must be decided without a query. The stapler carries needle
    # triangles (where the pseudo-normal sign, no longer used, was wrong).
    obj_asset = generate_object(category, 0, 0)
    ad = Adapter(hands[name], [obj_asset], [from_regions(obj_asset)], device,
                 AdaptConfig(num_samples=256, seed=5, weights={"pre": 3000.0}))
    obj, rp, rq, q, hs, osel = _state(ad, 16, shrink=0.9)
    rng = np.random.default_rng(0)
    walk = energy_data(ad.model, obj, rp, rq, q, hs, osel, requires_grad=False)
    queried, total = 0, 0
    for step in range(12):
        if step:
            rp = rp + rng.normal(0.0, 0.002, rp.shape)
            q = np.clip(q + rng.normal(0.0, 0.02, q.shape), hands[name].lower, hands[name].upper)
            walk.fk.root_pos.assign(rp.astype(np.float32))
            walk.fk.q.assign(q.astype(np.float32))
        before = walk.sphere_anchor.numpy().copy()
        grasp_energy(ad.model, walk)
        fresh = energy_data(ad.model, obj, rp, rq, q, hs, osel, requires_grad=False)
        grasp_energy(ad.model, fresh)
        np.testing.assert_array_equal(walk.sphere_sign.numpy(), fresh.sphere_sign.numpy())
        np.testing.assert_array_equal(walk.pre_sphere_sign.numpy(), fresh.pre_sphere_sign.numpy())
        np.testing.assert_allclose(walk.terms.numpy(), fresh.terms.numpy(), rtol=1e-5, atol=1e-9)  # GPU: atomic sums reorder
        if step:
            queried += int((walk.sphere_anchor.numpy() != before).any(-1).sum())
            total += before.shape[0] * before.shape[1]
    signs = walk.sphere_sign.numpy()
    assert (signs == -1).any() and (signs == 1).any() and (signs == 0).any()  # every answer occurs
    assert queried < 0.25 * total  # 2 mm / 0.02 rad steps: most spheres decided by their anchors
    forget_anchors(walk)
    grasp_energy(ad.model, walk)
    m = ad.model
    r = m.hand.point_radius.numpy()[m.sphere_start:m.sphere_start + m.num_spheres]
    lo, hi = ad.objects.box_lo.numpy()[0], ad.objects.box_hi.numpy()[0]
    for anchors, pos in ((walk.sphere_anchor, walk.point_pos_detached), (walk.pre_sphere_anchor, walk.pre_point_detached)):
        # forgotten: every sphere queried again, but those farther than their radius outside the object's bounding box
        x = pos.numpy()[:, m.sphere_start:m.sphere_start + m.num_spheres]
        gap = np.linalg.norm(np.maximum(np.maximum(lo - x, x - hi), 0), axis=-1) - r  # outside the box by the radius
        queried = anchors.numpy()[..., 0] < 1e3
        assert queried[gap < 0].all() and (gap[~queried] > 0).all() and 0 < queried.sum() < queried.size
    np.testing.assert_allclose(walk.terms.numpy(), fresh.terms.numpy(), rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("name,category", [("inspire", "drill"), ("shadow", "stapler")])
def test_keypoint_sphere_inside_test_against_trimesh(hands, name, category, device):
    """Each keypoint sphere's answer (clear of the object, centre inside, outside but overlapping) on fresh
    evaluations, where the bounding box, then the winding-number query decide, against trimesh's signed
    distance (containment and closest point), at the start pose and pulled into the object."""
    obj_asset = generate_object(category, 0, 0)
    mesh = trimesh.Trimesh(obj_asset.vertices, obj_asset.faces, process=False)
    ad = Adapter(hands[name], [obj_asset], [from_regions(obj_asset)], device, AdaptConfig(num_samples=256, seed=4))
    m = ad.model
    r = m.hand.point_radius.numpy()[m.sphere_start:m.sphere_start + m.num_spheres].astype(np.float64)
    answers = set()
    for shrink in (1.0, 0.8):
        obj, rp, rq, q, hs, osel = _state(ad, 8, shrink=shrink)
        d = energy_data(m, obj, rp, rq, q, hs, osel, requires_grad=False)
        grasp_energy(m, d)
        got = d.sphere_sign.numpy()[:, :m.num_spheres].copy()
        x = d.point_pos_detached.numpy()[:, m.sphere_start:m.sphere_start + m.num_spheres].reshape(-1, 3).astype(np.float64)
        _, dist, _ = trimesh.proximity.closest_point(mesh, x)
        sd = np.where(mesh.contains(x), -dist, dist).reshape(got.shape)
        want = np.where(r - sd > 0, np.sign(sd), 0.0)
        sure = (np.abs(sd) > 1e-5) & (np.abs(sd - r) > 1e-5)  # not on the surface or at a sphere's radius
        np.testing.assert_array_equal(got[sure], want[sure])
        answers |= set(np.unique(got[sure]).tolist())
    assert answers == {-1.0, 0.0, 1.0}


def test_squeeze_term_alone_matches_torch_reference_with_the_palm_reacting(hands, drill, device):
    # sqz without pre: the pre-grasp's kinematics are computed for it alone; some grasps have the palm touching
    ad = Adapter(hands["inspire"], [drill], [from_regions(drill)], device,
                 AdaptConfig(num_samples=128, seed=4, weights={**{t: 0.0 for t in TERMS}, "sqz": 30.0}, squeeze_contact=0.03))
    assert ad.model.use_sqz and not ad.model.use_pre and ad.model.use_pregrasp
    obj, rp, rq, q, hs, osel = _state(ad, 6, shrink=0.8)
    q = np.clip(q, ad.hand.lower + 1e-4, ad.hand.upper - 1e-4)
    d = energy_data(ad.model, obj, rp, rq, q, hs, osel)
    energy_and_gradient(ad.model, d, wp.Tape(), wp.ones(len(obj), dtype=float, device=ad.device))
    F = len(ad.hand.fingers)
    assert (d.squeeze_sel.numpy()[:, F:] >= 0).any(), "no palm point touches: the palm's reaction is untested"
    ref = _torch(ad)
    # a finger whose two closest candidates are equally close (to float32 round-off) pushes by either: left out
    x = torch.tensor(d.fk.point_pos.numpy(), dtype=torch.float64)
    tied = np.zeros(len(obj), bool)
    for idx in ref.touch:
        dist = np.sort(ref.meshes[0].distance(x[:, idx].reshape(-1, 3)).numpy().reshape(len(obj), -1), axis=1)
        tied |= dist[:, 1] - dist[:, 0] < 1e-6
    keep = np.nonzero(~tied)[0]
    assert len(keep) >= 3
    T = lambda x: torch.tensor(np.asarray(x, np.float32), dtype=torch.float64)  # noqa: E731
    qt, pt = T(q).requires_grad_(), T(rp).requires_grad_()
    tt = ref.terms(pt, T(rq), qt, torch.tensor(obj), torch.tensor(hs, dtype=torch.long), torch.tensor(osel, dtype=torch.long))
    tt[keep, TERMS.index("sqz")].sum().backward()
    sqz = d.terms.numpy()[:, TERMS.index("sqz")]
    assert (sqz > 0).all()
    np.testing.assert_allclose(sqz[keep], tt[keep, TERMS.index("sqz")].detach().numpy(), rtol=1e-4, atol=1e-7)
    # every other weight is 0: the total's gradient is the squeeze term's
    np.testing.assert_allclose(d.total.numpy(), 30.0 * sqz, rtol=1e-6)
    g, r = d.fk.q.grad.numpy()[keep] / 30.0, qt.grad.numpy()[keep]
    assert np.linalg.norm(r) > 0 and np.linalg.norm(g - r) <= 1e-4 * np.linalg.norm(r) + 1e-7
    # moving the whole hand changes no push (the touching set is held): no gradient in the root position but round-off
    assert np.abs(pt.grad.numpy()).max() < 1e-9
    assert np.abs(d.fk.root_pos.grad.numpy()[keep] / 30.0).max() <= 1e-4 * np.linalg.norm(r)


def test_torch_reference_gradient_matches_finite_differences(hands, drill, device):
    ad = Adapter(hands["inspire"], [drill], [from_regions(drill)], device, AdaptConfig(num_samples=128, seed=5))
    obj, rp, rq, q, hs, osel = _state(ad, 2)
    h = hands["inspire"]
    q = np.clip(q, h.lower + 1e-4, h.upper - 1e-4)  # starts are clipped to the limits, where the L1 limit term has a kink
    ref = _torch(ad)
    args = (torch.tensor(obj), torch.tensor(hs, dtype=torch.long), torch.tensor(osel, dtype=torch.long))

    def energy(q_, p_):
        return float(ref.total(ref.terms(torch.tensor(p_), torch.tensor(rq), torch.tensor(q_), *args)).sum())

    qt, pt = torch.tensor(q).requires_grad_(), torch.tensor(rp).requires_grad_()
    ref.total(ref.terms(pt, torch.tensor(rq), qt, *args)).sum().backward()
    eps = 1e-7
    for i in range(2):
        for j in range(q.shape[1]):
            a, b = q.copy(), q.copy()
            a[i, j] += eps
            b[i, j] -= eps
            fd = (energy(a, rp) - energy(b, rp)) / (2 * eps)
            assert fd == pytest.approx(float(qt.grad[i, j]), rel=1e-3, abs=1e-3)
        for j in range(3):
            a, b = rp.copy(), rp.copy()
            a[i, j] += eps
            b[i, j] -= eps
            fd = (energy(q, a) - energy(q, b)) / (2 * eps)
            assert fd == pytest.approx(float(pt.grad[i, j]), rel=1e-3, abs=1e-3)


def test_mesh_queries_of_the_reference_against_trimesh(drill):
    mesh = TorchMesh(drill.vertices, drill.faces, "cpu", torch.float64)
    pts = np.random.default_rng(0).uniform(drill.vertices.min(0) - 0.02, drill.vertices.max(0) + 0.02, (300, 3))
    tm = drill.trimesh()
    _, dist, _ = trimesh.proximity.closest_point(tm, pts)
    np.testing.assert_allclose(mesh.distance(torch.tensor(pts)).numpy(), dist, atol=1e-7)  # sqrt(d^2 + 1e-12)
    inside = tm.contains(pts)
    assert np.array_equal(mesh.winding_number(torch.tensor(pts)).numpy() > 0.5, inside)


def assert_same_optimisation(a, b, on_cpu, keys=("q", "root_pos"), atol=1e-4):
    """Two runs of one optimisation give the same grasps: bit for bit on the CPU. On a GPU the
    energy kernels' atomic adds sum in another order from run to run (floating-point addition is
    not associative), so there the results agree only to that round-off, grown over the iterations."""
    for k in keys:
        if on_cpu:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=atol, err_msg=k)


@pytest.mark.parametrize("name", ["inspire", "shadow"])
def test_optimiser_lowers_energy_keeps_limits_and_is_deterministic(hands, name, device, on_cpu):
    h = hands[name]
    cfg = AdaptConfig(num_samples=256, iterations=60, seed=11)
    r1 = Adapter(h, [box_asset()], [pinch_contacts()], device, cfg).run(4)
    r2 = Adapter(h, [box_asset()], [pinch_contacts()], device, AdaptConfig(num_samples=256, iterations=60, seed=11)).run(4)
    # the energy halves in 60 iterations; the Shadow's, every grasp's by a quarter (its pinch with the thumb's pad,
    # not its side, keeps the palm and the free fingers farther from the box: its stab and aux cannot fall as far)
    if name == "inspire":
        assert np.median(r1["energy"]) < 0.5 * np.median(r1["energy_initial"]), (r1["energy"], r1["energy_initial"])
    assert np.all(r1["energy"] < 0.75 * r1["energy_initial"]), (r1["energy"], r1["energy_initial"])
    assert np.all(r1["q"] >= h.lower - 1e-6) and np.all(r1["q"] <= h.upper + 1e-6)
    assert_same_optimisation(r1, r2, on_cpu)
    assert np.all(r1["accepted_steps"] > 0)
    # every finger with a target resolved to one of its candidates, on the right finger's links
    c = h.points
    for f in range(len(h.fingers)):
        assert np.all(c.finger[r1["hand_point"][:, f]] == f)
        assert np.all(np.isin(c.segment[r1["hand_point"][:, f]], [0, 1]))
    assert set(np.unique(r1["object_candidate"][:, h.fingers.index("index")])) <= {0, 1}


@pytest.mark.parametrize("name", ["inspire", "shadow"])
def test_contact_prior_alone_reaches_the_targets(hands, name, device):
    """With only the contact prior (and joint limits), the optimiser puts the designated
    fingers on their targets: the optimiser and the gradients do their job end to end."""
    cfg = AdaptConfig(num_samples=256, iterations=600, seed=2, close_gap=None)  # the optimiser alone, no closing
    cfg.weights.update(stab=0.0, aux=0.0, pen=0.0, spen=0.0)
    r = Adapter(hands[name], [box_asset()], [pinch_contacts()], device, cfg).run(8)
    target = np.nanmax(r["target_distance"], axis=1)
    assert np.median(target) < 0.004


def test_far_side_is_where_the_ray_through_the_object_leaves_it(device):
    from cordex_warp.adapt import far_side

    box = box_asset()  # 5 x 5 x 12 cm about the origin
    origin = np.array([[-0.025, 0.0, 0.01], [0.01, 0.025, -0.03], [0.1, 0.1, 0.07]])
    normal = np.array([[-2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # the last passes beside the box
    P, N = far_side(ObjectBatch.from_assets([box], device, 64), 0, origin, normal)
    assert np.allclose(P[:2], [[0.025, 0.0, 0.01], [0.01, -0.025, -0.03]], atol=1e-6)
    assert np.allclose(N[:2], [[1.0, 0, 0], [0, -1.0, 0]], atol=1e-6) and np.isnan(P[2]).all() and np.isnan(N[2]).all()


@pytest.mark.parametrize("name", ["inspire", "shadow"])
def test_power_starts_put_the_palm_on_the_far_side_of_the_fingers_targets(hands, name, device):
    """Index and middle on the box's -x face, the thumb on its +y face: the power-grasp starts put the palm's
    centre on the +x face, facing it (the back of a handle whose front the fingers hold); the other starts do not."""
    h = hands[name]
    face = lambda p, n: {"position": np.array([p]), "normal": np.array([n]), "confidence": np.ones(1)}  # noqa: E731
    cs = ContactSet("box", {"index": face([-0.025, 0.0, 0.02], [-1.0, 0, 0]), "middle": face([-0.025, 0.0, 0.0], [-1.0, 0, 0]),
                            "thumb": face([0.0, 0.025, 0.01], [0, 1.0, 0])})
    palm = h.aux.link == 0
    x, facing = {}, {}
    for frac in (0.0, 1.0):
        ad = Adapter(h, [box_asset()], [cs], device, AdaptConfig(num_samples=256, init_palm=frac, seed=4))
        obj, rp, rq, q, hs, osel = ad.initial_grasps(8)
        p, n = h.points_numpy(rp, rq, q, "aux")
        x[frac] = p[:, palm].mean(1)[:, 0]
        facing[frac] = -n[:, palm].mean(1)[:, 0]  # the palm's normal along -x: towards the +x face from outside
    # outside the +x face within 4 cm (a rigid fit of a pre-shape to targets 5 cm apart), facing it; the plain
    # starts' palms face away from it
    assert 0.025 < np.median(x[1.0]) < 0.065 and np.median(facing[1.0]) > 0.5, (x[1.0], facing[1.0])
    assert np.median(facing[0.0]) < 0.0, facing[0.0]


def test_robust_prior_lets_an_unreachable_layout_give_way_to_the_designated_finger(hands, drill, device):
    """The drill's index on the trigger, the other four fingers' targets 15 cm below it (out of reach
    together): with the quadratic prior the hand settles between the targets and the index ends far
    from its own; with ``prior_scale`` the far targets stop pulling and the index reaches the trigger."""
    h = hands["inspire"]
    idx = from_regions(drill).fingers["index"]
    far = {f: {"position": idx["position"][:1] + np.array([0.0, 0.0, -0.15]), "normal": idx["normal"][:1], "confidence": np.ones(1)}
           for f in h.fingers if f != "index"}
    cs = ContactSet(drill.name, {"index": idx, **far})
    index = {}
    for scale in (None, 0.01):
        r = Adapter(h, [drill], [cs], device, AdaptConfig(num_samples=256, iterations=150, seed=1, oversample=1,
                                                          prior_scale=scale, designated_weight=1.0)).run(4)
        index[scale] = np.median(r["target_distance"][:, h.fingers.index("index")])
    assert index[None] > 0.05 and index[0.01] < 0.3 * index[None]


def test_contacts_from_regions(drill, tmp_path):
    cs = from_regions(drill, k=3)
    assert set(cs.fingers) == {"index"}
    c = cs.fingers["index"]
    assert len(c["confidence"]) == 3 and c["confidence"].sum() == pytest.approx(1.0)
    # candidates lie on the functional region (nearest face is labelled functional)
    _, _, tri = trimesh.proximity.closest_point(drill.trimesh(), c["position"])
    assert np.all(np.isin(tri, drill.regions["functional_trigger"]))
    assert np.allclose(np.linalg.norm(c["normal"], axis=1), 1.0)
    p = str(tmp_path / "c.json")
    cs.object_path = str(tmp_path / "drill.usda")
    cs.save(p)
    back = ContactSet.load(p)
    np.testing.assert_allclose(back.fingers["index"]["position"], c["position"])
    assert json.load(open(p))["object"] == "drill.usda"
    two = from_regions(generate_object("spray_bottle", 0, 0))
    assert set(two.fingers) == {"index", "middle"}
    # index takes the upper band of a shared trigger
    assert two.fingers["index"]["position"][:, 2].mean() > two.fingers["middle"]["position"][:, 2].mean()


def test_adapt_files_writes_a_readable_grasp_set(tmp_path, drill, device):
    obj = str(tmp_path / "drill.usda")
    write_object_usd(drill, obj)
    con = str(tmp_path / "c.json")
    from_regions(drill, obj).save(con)
    out = str(tmp_path / "g" / "grasps.npz")
    s = adapt_files("inspire", [obj], [con], 3, out, device=device, config=AdaptConfig(iterations=20, num_samples=256))
    for k in ("grasps", "out", "contact_distance_mm", "penetration_mm"):
        assert k in s
    assert s["grasps"] == 3 and os.path.exists(out)
    with np.load(out) as z:  # readable without cordex
        meta = json.loads(str(z["meta"]))
        assert z["q"].shape == (3, 6) and z["root_quat"].shape == (3, 4)
    assert meta["format"] == "cordex-grasps" and meta["hand"] == "inspire" and len(meta["joints"]) == 12
    assert meta["objects"][0]["path"] == os.path.join("..", "drill.usda")
    meta2, arrays = load_grasps(out)
    assert os.path.samefile(meta2["objects"][0]["path"], obj)
    assert np.allclose(np.linalg.norm(arrays["root_quat"], axis=1), 1.0)


def test_adapt_bad_inputs(tmp_path, drill, device):
    obj = str(tmp_path / "drill.usda")
    write_object_usd(drill, obj)
    good = from_regions(drill, obj)
    out = str(tmp_path / "g.npz")
    cfg = AdaptConfig(iterations=2, num_samples=64)

    def write(cs, name):
        p = str(tmp_path / name)
        cs.save(p)
        return p

    far = ContactSet(drill.name, {"index": {"position": good.fingers["index"]["position"] + 0.05,
                                            "normal": good.fingers["index"]["normal"], "confidence": np.ones(3)}})
    with pytest.raises(CordexError, match="from the surface"):
        adapt_files("inspire", [obj], [write(far, "far.json")], 2, out, device, cfg)
    nan = json.load(open(write(good, "nan.json")))
    nan["fingers"]["index"][0]["position"][0] = float("nan")
    with open(tmp_path / "nan.json", "w") as f:
        json.dump(nan, f)
    with pytest.raises(CordexError, match="NaN"):
        adapt_files("inspire", [obj], [str(tmp_path / "nan.json")], 2, out, device, cfg)
    # a finger the hand does not have
    from test_hands import TWO_FINGER_ANN, TWO_FINGER_URDF

    from cordex_warp.hands import load_hand

    (tmp_path / "gripper.urdf").write_text(TWO_FINGER_URDF)
    (tmp_path / "gripper.cordex.json").write_text(json.dumps(TWO_FINGER_ANN))
    wrong = ContactSet(drill.name, {"ring": good.fingers["index"]})
    with pytest.raises(CordexError, match="not a finger of hand"):
        Adapter(load_hand(str(tmp_path / "gripper.urdf")), [drill], [wrong], device, cfg)
    with pytest.raises(CordexError, match="missing mesh prim|no such file"):
        adapt_files("inspire", [str(tmp_path / "nothing.usda")], [write(good, "g.json")], 2, out, device, cfg)
    assert not os.path.exists(out)
    with pytest.raises(CordexError, match="one contacts file per object"):
        adapt_files("inspire", [obj, obj], [write(good, "g.json")], 2, out, device, cfg)


def test_cli_contacts_and_adapt(tmp_path, device):
    from click.testing import CliRunner

    from cordex_warp.cli import main

    r = CliRunner()
    assert r.invoke(main, ["objects", "generate", "--category", "syringe", "--count", "1", "--out", str(tmp_path)]).exit_code == 0
    obj = str(tmp_path / "syringe_s0_0000.usda")
    con = str(tmp_path / "c.json")
    res = r.invoke(main, ["contacts", "from-regions", obj, "--out", con, "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["fingers"] == {"thumb": 3}
    res = r.invoke(main, ["adapt", "--hand", "shadow", "--object", obj, "--contacts", con, "--num", "2", "--iterations", "5",
                          "--samples", "128", "--device", device, "--out", str(tmp_path / "g.npz"), "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["grasps"] == 2 and {"contact_distance_mm", "penetration_mm", "out"} <= set(s)
    res = r.invoke(main, ["adapt", "--hand", "shadow", "--object", obj, "--contacts", con, "--num", "0", "--out", str(tmp_path / "x.npz")])
    assert res.exit_code == 2 and "--num" in res.stderr


def test_closing_brings_every_closing_joint_to_contact_or_its_limit(hands, device):
    """After optimising, each closing actuator advanced until what it moves touches (analytic box oracle)."""
    from test_verify import hand_box_clearance

    h = hands["inspire"]
    cfg = AdaptConfig(num_samples=256, iterations=30, seed=3)
    r = Adapter(h, [box_asset()], [pinch_contacts()], device, cfg).run(4)
    half = np.array([0.025, 0.025, 0.06])
    moved = {a: {l for l in range(h.num_links) if any(h.link_joint[k] >= 0 and h.joint_src[h.link_joint[k]] == a
                                                     for k in _chain(h, l))} for a in range(h.dof)}
    checked = 0
    for i in range(4):
        for a in np.nonzero(h.close_direction)[0]:
            at_limit = r["q"][i, a] >= h.upper[a] - 1e-5
            c = hand_box_clearance(h, r["root_pos"][i], r["root_quat"][i], r["q"][i], moved[a], np.zeros(3), half)
            assert at_limit or c < cfg.close_gap + 1.5e-3, (i, a, c)
            # and fingers that ended inside were backed off (open limit aside)
            assert r["q"][i, a] <= h.lower[a] + 1e-5 or c > -1.0e-3, (i, a, c)
            checked += not at_limit
    assert checked > 0


def test_closing_never_leaves_a_grasp_deeper_in_the_object(hands, device, on_cpu):
    """Backing a finger off only helps when the object is in front of it: with the object behind it
    (the Inspire thumb's back against a spray bottle), opening drove it 2 cm in; the closing must
    not make any grasp's interpenetration worse than the optimiser left it."""
    a = generate_object("spray_bottle", 0, 0)
    # oversample 1: the selection after the closing would keep different grasps of the two runs
    cfg = lambda gap: AdaptConfig(num_samples=1024, iterations=300, seed=0, close_gap=gap, oversample=1)  # noqa: E731
    before = Adapter(hands["inspire"], [a], [from_regions(a)], device, cfg(None)).run(8)
    after = Adapter(hands["inspire"], [a], [from_regions(a)], device, cfg(AdaptConfig.close_gap)).run(8)
    drift = np.abs(after["root_pos"] - before["root_pos"]).max(axis=1)
    same = drift <= 1.0e-4  # the same optimisation
    # bit for bit on the CPU; on a GPU the atomic sums' round-off, grown over 300 iterations, can take a grasp
    # elsewhere (one of 8 moved 1 mm on an H200): compare the closing on the grasps whose optimisation agreed
    if on_cpu:
        assert_same_optimisation(before, after, on_cpu, keys=("root_pos",))
    assert same.sum() >= 6, drift
    assert (after["penetration"][same] <= before["penetration"][same] + 1.0e-3).all(), (before["penetration"], after["penetration"])


def _chain(h, link):
    out = []
    while link > 0:
        out.append(link)
        link = int(h.link_parent[link])
    return out


def test_graph_captured_optimisation_runs_every_iteration(hands, device, on_cpu, monkeypatch):
    """A captured graph is recorded, not run: the captured loops (the optimiser's iterations and the
    closing's steps) must match the plain launches. On the CPU ``capture=True`` replays a recorded
    Warp graph; on a GPU the default (``capture=None``) is the CUDA graph (``pytest --device cuda:0``)."""
    from test_verify import count_graph_replays

    replays = count_graph_replays(monkeypatch)
    cfg = lambda: AdaptConfig(num_samples=128, iterations=6, seed=5, close_steps=4, oversample=1)  # noqa: E731
    run = lambda capture: Adapter(hands["inspire"], [box_asset()], [pinch_contacts()], device, cfg()).run(2, capture=capture)  # noqa: E731
    plain = run(False)
    assert not replays
    graph = run(True if on_cpu else None)  # None: a CUDA graph on CUDA devices, plain launches on the CPU
    c = cfg()
    assert len(replays) == (c.iterations - 1) + (c.close_steps - 1)  # the first pass of each loop runs, the rest replay
    assert_same_optimisation(plain, graph, on_cpu, keys=("q", "root_pos", "root_quat"), atol=1e-5)
    if not on_cpu:
        np.testing.assert_allclose(plain["energy"], graph["energy"], rtol=1e-4)


def cylinder_asset():
    m = trimesh.creation.cylinder(radius=0.022, height=0.14, sections=48)
    side = np.nonzero(np.abs(m.face_normals[:, 2]) < 0.5)[0]
    a = ObjectAsset("cylinder", "test", np.asarray(m.vertices), np.asarray(m.faces), np.full((len(m.faces), 3), 0.6),
                    {"functional_side": side}, [np.asarray(m.vertices)], ("thumb", "index"))
    return a.compute_mass_properties(500.0)


def _finger_contact_oracle(h, r, i, f, mesh):
    """Independent of the Warp kernels: NumPy FK of the finger's contact candidates, trimesh distances."""
    pts, _ = h.points_numpy(r["root_pos"][i : i + 1], r["root_quat"][i : i + 1], r["q"][i : i + 1])
    base = h.point_slices["contact"].start
    sel = base + np.nonzero((h.contacts.finger == f) & np.isin(h.contacts.segment, [0, 1]))[0]
    return trimesh.proximity.closest_point(mesh, pts[0, sel])[1].min()


@pytest.mark.parametrize("what,name", [("box", "inspire"), ("box", "shadow"),
                                       ("box_regions", "inspire"), ("box_regions", "shadow"),
                                       ("cylinder", "inspire"), ("cylinder", "shadow"), ("syringe", "inspire"), ("syringe", "shadow"),
                                       ("drill", "inspire"), ("drill", "shadow"), ("spray_bottle", "inspire"), ("spray_bottle", "shadow")])
def test_most_grasps_touch_their_targets_without_penetrating(hands, name, what, device):
    """The issue's bar on simple objects and a generated object with contacts from its labelled
    regions: most grasps end with every designated finger within 2 mm of the surface, less than
    1 mm of interpenetration and the joints within their limits."""
    h = hands[name]
    if what == "box":  # a two-finger pinch at the centres of opposite faces
        asset, cs = box_asset(), pinch_contacts()
    elif what == "box_regions":  # candidates from the box's labelled sides, as for the cylinder
        asset = box_asset()
        cs = from_regions(asset)
    elif what == "cylinder":
        asset = cylinder_asset()
        cs = from_regions(asset)
    else:
        asset = generate_object(what, 0, 0)
        cs = from_regions(asset)
    # the default object sampling of the penetration term: at half of it (5 mm apart on the box) the Inspire palm's
    # edge pressed 1-2 mm into the box between the samples
    r = Adapter(h, [asset], [cs], device, AdaptConfig(iterations=300, seed=0)).run(8)
    cd = np.nanmax(r["contact_distance"], axis=1)
    ok = (cd < 0.002) & (r["penetration"] < 0.001) & (r["joint_violation"] <= 1e-6)
    assert ok.mean() >= 0.5, (cd, r["penetration"])
    # the reported contact distance against NumPy FK + trimesh on two grasps
    mesh = asset.trimesh()
    for i in range(2):
        for f in np.nonzero(~np.isnan(r["contact_distance"][i]))[0]:
            assert r["contact_distance"][i, f] == pytest.approx(_finger_contact_oracle(h, r, i, f, mesh), abs=2e-5)


def test_oversampling_keeps_the_grasps_that_touch_without_penetrating_then_the_lowest_energy(hands, device, on_cpu):
    h = hands["inspire"]
    objs = [box_asset(), cylinder_asset()]
    sets = [pinch_contacts(), from_regions(objs[1])]
    cfg = lambda k: AdaptConfig(num_samples=128, iterations=8, seed=4, oversample=k, select_touch=None)  # noqa: E731
    full = Adapter(h, objs, sets, device, cfg(1)).run(6)  # the same optimisation, all of it
    cd = np.nanmax(full["contact_distance"], axis=1)
    good = (cd < 0.002) & (full["penetration"] < 0.001) & (full["joint_violation"] <= 1e-6)
    lowest = [set(np.nonzero(full["object_index"] == o)[0][np.argsort(full["energy"][full["object_index"] == o])[:3]]) for o in range(2)]
    assert not all(good[list(lo)].all() for lo in lowest)  # energy alone would keep failing grasps here
    kept = Adapter(h, objs, sets, device, cfg(2)).run(3)
    np.testing.assert_array_equal(kept["object_index"], [0, 0, 0, 1, 1, 1])
    assert all(len(v) == 6 for v in kept.values())
    for o in range(2):
        i = np.nonzero(full["object_index"] == o)[0]
        # good grasps first (lowest energy among them), then the lowest-energy of the rest
        order = sorted(i, key=lambda j: (not good[j], full["energy"][j]))[:3]
        mine, theirs = np.sort(kept["energy"][kept["object_index"] == o]), np.sort(full["energy"][order])
        if on_cpu:  # the same optimisation bit for bit; GPU atomics reorder the energy's float sums
            np.testing.assert_array_equal(mine, theirs)
        else:
            np.testing.assert_allclose(mine, theirs, rtol=1e-4)


def test_oversampling_prefers_grasps_whose_thumb_and_fingers_touch(hands, device, on_cpu):
    h = hands["inspire"]
    objs = [box_asset(), cylinder_asset()]
    sets = [pinch_contacts(), from_regions(objs[1])]
    cfg = lambda k: AdaptConfig(num_samples=128, iterations=8, seed=1, oversample=k)  # noqa: E731
    full = Adapter(h, objs, sets, device, cfg(1)).run(8)  # the same optimisation, all of it
    kept = Adapter(h, objs, sets, device, cfg(2)).run(4)  # the default select_touch: 2 mm
    cd = np.nanmax(full["contact_distance"], axis=1)
    good = (cd < 0.002) & (full["penetration"] < 0.001) & (full["joint_violation"] <= 1e-6)
    open_ok = full["open_penetration"] < 0.001
    off = ~(full["finger_contact"] < 0.002)
    thumb = h.fingers.index("thumb")
    changed = []
    for o in range(2):
        i = np.nonzero(full["object_index"] == o)[0]
        # the checks, the pre-grasp, then the thumb touching, then the fewest fingers off, then the energy
        order = sorted(i, key=lambda j: (not good[j], not open_ok[j], bool(off[j, thumb]), int(off[j].sum()), full["energy"][j]))[:4]
        changed.append(set(order) != set(sorted(i, key=lambda j: (not good[j], not open_ok[j], full["energy"][j]))[:4]))
        mine, theirs = np.sort(kept["energy"][kept["object_index"] == o]), np.sort(full["energy"][order])
        if on_cpu:
            np.testing.assert_array_equal(mine, theirs)
        else:
            np.testing.assert_allclose(mine, theirs, rtol=1e-4)
    # on the CPU (this seed, bit for bit) the touch preference keeps other grasps than the checks and the energy alone
    assert any(changed) or not on_cpu


def test_reported_interpenetration_matches_the_analytic_depth_of_every_primitive(hands, device):
    """On the box pinch (where the Inspire palm ends pressed into the box), the interpenetration
    the adaptation reports is the depth of the hand's primitives in the box: dense points on every
    capsule axis and box surface against the box's analytic signed distance. With only its
    keypoint spheres the palm's face went unmeasured (1.2 mm reported, 4.7 mm deep)."""
    from cordex_warp.transforms import quat_to_mat

    h = hands["inspire"]
    r = Adapter(h, [box_asset()], [pinch_contacts()], device, AdaptConfig(num_samples=1024, seed=0, oversample=1)).run(8)
    half = np.array([0.025, 0.025, 0.06])

    def box_sdf(x):
        d = np.abs(x) - half
        return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)

    u = np.linspace(-1, 1, 25)
    shell = np.stack(np.meshgrid(u, u, u), -1).reshape(-1, 3)
    shell = shell[np.abs(shell).max(1) == 1]
    R, P = h.fk_numpy(r["root_pos"], r["root_quat"], r["q"])
    depth = np.zeros(len(r["q"]))
    for i in range(len(depth)):
        for g in h.geoms:
            if g.kind == "box":
                pts, rad = shell * np.asarray(g.size), 0.0
            else:
                pts, rad = np.stack([np.zeros(25), np.zeros(25), np.linspace(-g.size[1], g.size[1], 25)], 1), g.size[0]
            x = pts @ (R[i, g.link] @ quat_to_mat(g.pose.q)).T + R[i, g.link] @ g.pose.p + P[i, g.link]
            depth[i] = max(depth[i], (rad - box_sdf(x)).max())
    assert depth.max() > 0.002  # the case this is about: something is well inside
    np.testing.assert_allclose(r["penetration"], depth, atol=5e-4)


@pytest.mark.parametrize("name", ["inspire", "shadow"])
def test_sample_hit_mask_is_a_numpy_inside_test_of_every_primitive(hands, drill, name, device):
    """The penetration term's hit mask (which primitives each object sample is inside; most pairs are cut by
    bounding spheres before the primitive's own test) against every pair tested in NumPy, from the hand's NumPy
    forward kinematics, on grasps pulled into the drill. Only samples on a primitive's surface may differ."""
    from cordex_warp.transforms import quat_to_mat

    h = hands[name]
    ad = Adapter(h, [drill], [from_regions(drill)], device, AdaptConfig(num_samples=512, seed=2))
    obj, rp, rq, q, hs, osel = _state(ad, 6, shrink=0.7)
    d = energy_data(ad.model, obj, rp, rq, q, hs, osel, requires_grad=False)
    grasp_energy(ad.model, d)
    hits = d.sample_hits.numpy().copy()
    x = ad.objects.samples.numpy()[0].astype(np.float64)  # (S, 3) the drill's samples, object frame
    R, P = h.fk_numpy(rp.astype(np.float32).astype(np.float64), rq, q.astype(np.float32).astype(np.float64))
    expect, margin = np.zeros_like(hits), np.full(hits.shape, np.inf)
    for g, geom in enumerate(h.geoms):
        for i in range(len(q)):
            Rg = R[i, geom.link] @ quat_to_mat(geom.pose.q)
            local = (x - (R[i, geom.link] @ geom.pose.p + P[i, geom.link])) @ Rg  # world -> primitive frame
            r, hl = geom.size[0], geom.size[1]
            if geom.kind == "capsule":
                depth = r - np.linalg.norm(local - np.stack([0 * local[:, 0], 0 * local[:, 0], np.clip(local[:, 2], -hl, hl)], 1), axis=1)
            elif geom.kind == "sphere":
                depth = r - np.linalg.norm(local, axis=1)
            elif geom.kind == "cylinder":
                depth = np.minimum(r - np.linalg.norm(local[:, :2], axis=1), hl - np.abs(local[:, 2]))
            else:
                depth = (np.asarray(geom.size) - np.abs(local)).min(1)
            expect[i] |= np.where(depth > 0, 1 << min(g, 30), 0)
            margin[i] = np.minimum(margin[i], np.abs(depth))
    assert (expect != 0).sum() > 20  # the case this is about: samples inside several primitives
    differ = hits != expect
    assert (margin[differ] < 1e-5).all(), (differ.sum(), margin[differ].max())
    assert differ.mean() < 1e-3


@wp.kernel
def _core_points_kernel(kind: wp.array(dtype=wp.int32), size: wp.array(dtype=wp.vec3), out: wp.array2d(dtype=wp.vec3)):
    g, k = wp.tid()
    p, r = primitive_core_point(kind[g], size[g], k)
    out[g, k] = p


def test_numpy_core_points_match_the_closing_kernels(hands, device):
    """The lever bounds of the closing step are computed on the NumPy twin of the kernels' core points."""
    from cordex_warp.adapt import geom_core_points
    from cordex_warp.kernels.losses import geom_arrays
    from cordex_warp.kernels.proximity import CORE_POINTS
    from cordex_warp.transforms import quat_to_mat

    for h in hands.values():
        ga = geom_arrays(h.geoms, device)
        out = wp.zeros((len(h.geoms), CORE_POINTS), dtype=wp.vec3, device=device)
        wp.launch(_core_points_kernel, dim=out.shape, inputs=[ga["kind"], ga["size"]], outputs=[out], device=device)
        local = out.numpy().astype(np.float64)
        expect = np.stack([local[g] @ quat_to_mat(geom.pose.q).T + geom.pose.p for g, geom in enumerate(h.geoms)])
        np.testing.assert_allclose(geom_core_points(h), expect, atol=1e-6)
