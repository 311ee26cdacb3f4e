"""Grasp recovery from a D(R,O) distance matrix (cordex_warp.training.recovery): the hand cloud,
multilateration, per-link Kabsch, IK, the whole recovery with and without noise, grasp-set output,
bad input. Accuracy bounds were measured (see each test) and carry a margin."""

import numpy as np
import pytest
import torch
from conftest import random_grasps

from cordex_warp.errors import CordexError

HANDS = ("inspire", "shadow")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def drill(tmp_path_factory):
    """A generated drill, its USD file and 512 surface points (the D(R,O) anchors)."""
    from cordex_warp.geometry import surface_samples
    from cordex_warp.objects import generate_object
    from cordex_warp.scenes.object_usd import write_object_usd

    asset = generate_object("drill", seed=0, index=0)
    path = str(tmp_path_factory.mktemp("objects") / f"{asset.name}.usda")
    write_object_usd(asset, path)
    pts, _, _ = surface_samples(asset.vertices, asset.faces, 512, seed=0)
    return asset, path, pts


@pytest.fixture(scope="module")
def recoverers(hands, device):
    """One GraspRecovery per hand, in torch on the device under test (``--device cuda:0``) where torch has it."""
    from cordex_warp.training.recovery import GraspRecovery

    dev = device if str(device).startswith("cuda") and torch.cuda.is_available() else "cpu"
    return {n: GraspRecovery(hands[n], device=dev) for n in HANDS}


def grasps_near(hand, obj, n, rng, spread=0.05):
    """Random grasps within the limits, the root within ``spread`` of an object point."""
    from cordex_warp.transforms import quat_normalize

    rp = obj[rng.integers(0, len(obj), n)] + rng.normal(size=(n, 3)) * spread
    return rp, quat_normalize(rng.normal(size=(n, 4))), hand.random_q(n, rng)


def recover(rec, hand, obj, rng, n=16, noise=0.0):
    from cordex_warp.training.recovery import hand_object_distances

    rp, rq, q = grasps_near(hand, obj, n, rng)
    D = hand_object_distances(rec.cloud, hand, rp, rq, q, obj)
    if noise:
        D = np.abs(D + rng.normal(size=D.shape) * noise)
    out = rec(obj, D)
    truth = rec.cloud.world(hand, rp, rq, q)
    got = rec.cloud.world(hand, out["root_pos"], out["root_quat"], out["q"])
    return out, q, np.linalg.norm(got - truth, axis=-1).mean(-1), np.abs(out["q"] - q).max(-1), truth


# ---------------------------------------------------------------------------------------------- config, cloud
def test_config_is_keyword_only_and_checked():
    from cordex_warp.config import to_dict
    from cordex_warp.training.recovery import RecoveryConfig

    cfg = RecoveryConfig()
    assert (cfg.num_points, cfg.iterations, cfg.dq_clip) == (512, 64, 0.5)
    assert to_dict(cfg)["weighting"] == "inverse_square"
    with pytest.raises(TypeError):
        RecoveryConfig(256)
    with pytest.raises(CordexError, match="recovery.iterations"):
        RecoveryConfig(iterations=-1)
    with pytest.raises(CordexError, match="recovery.weighting"):
        RecoveryConfig(weighting="nearest")
    with pytest.raises(CordexError, match="recovery.min_link_points"):
        RecoveryConfig(min_link_points=2)


@pytest.mark.parametrize("name", HANDS)
def test_hand_cloud_per_link_and_deterministic(hands, name):
    from cordex_warp.training.recovery import RecoveryConfig, hand_cloud

    hand = hands[name]
    cloud = hand_cloud(hand)
    assert len(cloud) == 512 and cloud.hand == name
    with_geom = sorted({g.link for g in hand.geoms})
    assert cloud.links.tolist() == with_geom
    for l in with_geom:
        pts = cloud.canonical[cloud.link == l]
        assert len(pts) >= 4
        s = np.linalg.svd(pts - pts.mean(0), compute_uv=False)
        assert s[1] > 1e-3 * s[0], hand.links[l].name  # not collinear
    # canonical = the open pose's FK of the link-frame points
    R, T = hand.fk_numpy(np.zeros((1, 3)), [[1.0, 0, 0, 0]], hand.open_pose[None])
    np.testing.assert_allclose(np.einsum("pij,pj->pi", R[0][cloud.link], cloud.local) + T[0][cloud.link], cloud.canonical, atol=1e-12)
    # every point on the surface of its link's primitives (capsules: radius from the axis segment)
    for g in hand.geoms:
        if g.kind != "capsule":
            continue
        p = (cloud.local[cloud.link == g.link] - g.pose.p) @ g.pose.R
        seg = np.stack([np.zeros(len(p)), np.zeros(len(p)), np.clip(p[:, 2], -g.size[1], g.size[1])], 1)
        d = np.linalg.norm(p - seg, axis=1)
        if sum(1 for h in hand.geoms if h.link == g.link) == 1:
            np.testing.assert_allclose(d, g.size[0], atol=1e-9)
    again = hand_cloud(hand)
    np.testing.assert_array_equal(again.local, cloud.local)
    assert not np.array_equal(hand_cloud(hand, RecoveryConfig(seed=1)).local, cloud.local)
    small = hand_cloud(hand, RecoveryConfig(num_points=128))
    assert len(small) == 128 and min(small.counts().values()) >= 4
    with pytest.raises(CordexError, match="recovery.num_points"):
        hand_cloud(hand, RecoveryConfig(num_points=len(with_geom) * 4 - 1))


# ---------------------------------------------------------------------------------------------- multilateration
@pytest.mark.parametrize("name", HANDS)
@pytest.mark.parametrize("weighting", ["none", "inverse_square"])
def test_multilateration_exact(hands, recoverers, rng, name, weighting):
    from cordex_warp.training.recovery import multilaterate

    hand, cloud = hands[name], recoverers[name].cloud
    rp, rq, q = grasps_near(hand, rng.uniform(-0.1, 0.1, (8, 3)), 4, rng)
    x = cloud.world(hand, rp, rq, q)
    anchors = rng.uniform(-0.1, 0.1, (4, 64, 3)) + rng.normal(size=(4, 1, 3)) * 0.05  # per-grasp anchors
    D = np.linalg.norm(x[:, :, None] - anchors[:, None], axis=-1)
    got, cond = multilaterate(torch.tensor(anchors), torch.tensor(D), weighting)
    assert np.abs(got.numpy() - x).max() < 1e-6  # measured ~1e-15 m
    assert cond.min() > 0.1
    shared = anchors[0]  # one anchor set for all grasps
    D = np.linalg.norm(x[:, :, None] - shared[None, None], axis=-1)
    got, _ = multilaterate(torch.tensor(shared), torch.tensor(D), weighting)
    assert np.abs(got.numpy() - x).max() < 1e-6


def test_multilateration_degenerate_anchors(rng):
    """Coplanar anchors: the in-plane components stay exact, the normal one goes to the plane
    (both mirror images fit), conditioning reads 0; collinear anchors likewise along the line."""
    from cordex_warp.training.recovery import multilaterate

    x = rng.uniform(-0.1, 0.1, (1, 20, 3))
    plane = np.concatenate([rng.uniform(-0.1, 0.1, (50, 2)), np.full((50, 1), 0.02)], 1)
    D = np.linalg.norm(x[:, :, None] - plane[None, None], axis=-1)
    for w in ("none", "inverse_square"):
        got, cond = multilaterate(torch.tensor(plane), torch.tensor(D), w)
        got = got.numpy()
        assert np.all(np.isfinite(got)) and cond.max() < 1e-12
        np.testing.assert_allclose(got[..., :2], x[..., :2], atol=1e-9)
        np.testing.assert_allclose(got[..., 2], 0.02, atol=1e-9)
    line = np.outer(rng.uniform(-0.1, 0.1, 30), [1.0, 0, 0])
    D = np.linalg.norm(x[:, :, None] - line[None, None], axis=-1)
    got, _ = multilaterate(torch.tensor(line), torch.tensor(D))
    np.testing.assert_allclose(got.numpy()[..., 0], x[..., 0], atol=1e-9)
    np.testing.assert_allclose(got.numpy()[..., 1:], 0.0, atol=1e-9)


# ---------------------------------------------------------------------------------------------- Kabsch
def test_kabsch_recovers_rigid_transforms(rng):
    from cordex_warp.training.recovery import kabsch
    from cordex_warp.transforms import quat_normalize, quat_to_mat

    R = quat_to_mat(quat_normalize(rng.normal(size=(32, 4))))
    t = rng.normal(size=(32, 3))
    src = rng.normal(size=(32, 10, 3)) * 0.03
    src[:8, :, 2] = 0.0  # planar point sets: the SVD's reflection must be flipped
    dst = np.einsum("bij,bkj->bki", R, src) + t[:, None]
    Rg, tg = kabsch(torch.tensor(src), torch.tensor(dst))
    np.testing.assert_allclose(Rg.numpy(), R, atol=1e-9)
    np.testing.assert_allclose(tg.numpy(), t, atol=1e-9)
    np.testing.assert_allclose(torch.det(Rg).numpy(), 1.0, atol=1e-12)
    # a mirrored target still gives a rotation; padding (weight 0) is ignored
    _, _ = kabsch(torch.tensor(src), torch.tensor(dst * np.array([1, 1, -1])))
    w = np.ones((32, 10))
    w[:, 7:] = 0
    junk = dst.copy()
    junk[:, 7:] += 5.0
    Rw, tw = kabsch(torch.tensor(src), torch.tensor(junk), torch.tensor(w))
    np.testing.assert_allclose(Rw.numpy(), R, atol=1e-9)
    np.testing.assert_allclose(tw.numpy(), t, atol=1e-9)


@pytest.mark.parametrize("name", HANDS)
def test_link_transforms_are_the_link_poses(hands, recoverers, rng, name):
    from cordex_warp.training.recovery import link_transforms

    hand, cloud = hands[name], recoverers[name].cloud
    rp, rq, q = random_grasps(hand, 5, rng)
    R, T = hand.fk_numpy(rp, rq, q)
    Rg, tg = link_transforms(cloud, torch.tensor(cloud.world(hand, rp, rq, q)))
    np.testing.assert_allclose(Rg.numpy(), R[:, cloud.links], atol=1e-9)
    np.testing.assert_allclose(tg.numpy(), T[:, cloud.links], atol=1e-9)


# ---------------------------------------------------------------------------------------------- IK
@pytest.mark.parametrize("name", HANDS)
def test_ik_jacobian_matches_finite_differences(hands, recoverers, rng, name):
    from cordex_warp.training.kinematics import TorchHandFK, quat_wxyz_mul, rotvec_to_quat_wxyz
    from cordex_warp.training.recovery import _Jacobian, _points

    hand, cloud = hands[name], recoverers[name].cloud
    fk = TorchHandFK(hand, dtype=torch.float64)
    rp, rq, q = (torch.tensor(a) for a in random_grasps(hand, 2, rng))
    link, local = torch.as_tensor(cloud.link, dtype=torch.long), torch.tensor(cloud.local)
    dof, V = hand.dof, hand.dof + 6

    def f(v):
        return _points(fk.link_stack(rp + v[:, dof:dof + 3], quat_wxyz_mul(rotvec_to_quat_wxyz(v[:, dof + 3:]), rq), q + v[:, :dof]),
                       local, link)

    jac = _Jacobian(hand, torch.float64, "cpu")
    mats, x = fk.link_stack(rp, rq, q), f(torch.zeros(2, V))
    J = jac.point_jacobian(mats, x, link, rp)
    eps = 1e-6
    Jn = torch.stack([(f(eps * torch.eye(V)[k].expand(2, V)) - f(-eps * torch.eye(V)[k].expand(2, V))) / (2 * eps)
                      for k in range(V)], -1)
    assert (J - Jn).abs().max() < 1e-7
    r = torch.tensor(rng.normal(size=x.shape)) * 0.01
    H, g = jac.normal_equations(mats, x, r, torch.nn.functional.one_hot(link, hand.num_links).double(), rp)
    Jf = J.reshape(2, -1, V)
    torch.testing.assert_close(H, Jf.transpose(1, 2) @ Jf, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(g, torch.einsum("brv,br->bv", Jf, r.reshape(2, -1)), atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("name", HANDS)
def test_recovery_exact_from_noiseless_distances(hands, recoverers, drill, rng, name):
    """Measured (16 grasps): point error ~1e-6 mm, joint error ~1e-7 rad, 6-10 iterations (7-14 over
    64 grasps)."""
    hand, rec = hands[name], recoverers[name]
    out, q, err, qerr, _ = recover(rec, hand, drill[2], rng)
    assert err.mean() * 1000 < 1e-3 and err.max() * 1000 < 1e-2  # mm; the brief asks < 1 mm
    assert qerr.max() < 1e-4
    assert out["residual_mm"].max() < 1e-3 and out["fit_mm"].max() < 1e-6
    assert out["distance_residual_mm"].max() < 1e-3
    assert out["iterations"].max() <= 64 and out["residual_initial_mm"].min() > out["residual_mm"].max()
    assert np.all(out["q"] >= hand.lower) and np.all(out["q"] <= hand.upper)
    np.testing.assert_allclose(np.linalg.norm(out["root_quat"], axis=1), 1.0, atol=1e-12)
    assert np.all(out["root_quat"][:, 0] >= 0)


# (hand, noise mm): bounds on the mean and worst point error (mm), the median and worst joint error (rad)
NOISE_BOUNDS = {("inspire", 2.0): (0.15, 0.4, 0.008, 0.03), ("shadow", 2.0): (0.25, 0.6, 0.06, 0.15),
                ("inspire", 5.0): (0.4, 1.0, 0.02, 0.06), ("shadow", 5.0): (0.6, 1.5, 0.12, 0.3)}


@pytest.mark.parametrize("name, noise_mm", sorted(NOISE_BOUNDS))
def test_recovery_degrades_gracefully_with_noise(hands, recoverers, drill, rng, name, noise_mm):
    """Gaussian noise on every distance. Measured (16-64 grasps, a few seeds), Inspire / Shadow:
    2 mm noise -> multilaterated points off by 0.6-0.7 / 0.75-0.8 mm, the recovered hand points by
    0.05-0.06 / 0.10 mm mean (worst grasp 0.08-0.16 / 0.23-0.26 mm), joints by 0.0024 / 0.02-0.027 rad
    median (worst 0.007-0.01 / 0.05); 5 mm noise -> 0.15-0.18 / 0.24 mm mean points (worst 0.3-0.4 /
    0.4-0.66), joints 0.006-0.009 / 0.05 rad median (worst 0.02-0.024 / 0.09-0.13). The bounds
    (NOISE_BOUNDS) leave a margin of 2-3x. The Shadow's small distal links carry 8-15 points, so its
    joints are the less certain."""
    hand, rec = hands[name], recoverers[name]
    point_mean, point_max, joint_median, joint_max = NOISE_BOUNDS[(name, noise_mm)]
    out, q, err, qerr, truth = recover(rec, hand, drill[2], rng, n=16, noise=noise_mm / 1000)
    multilat = np.linalg.norm(out["points"] - truth, axis=-1).mean(-1) * 1000
    assert multilat.mean() < 0.6 * noise_mm  # each point alone
    assert err.mean() * 1000 < point_mean and err.max() * 1000 < point_max  # per link averaged, then IK
    assert np.median(qerr) < joint_median and qerr.max() < joint_max
    assert np.all(out["q"] >= hand.lower) and np.all(out["q"] <= hand.upper)
    assert 0.6 * noise_mm < np.mean(out["distance_residual_mm"]) < 1.2 * noise_mm  # it fits the noise, not more


@pytest.mark.parametrize("name", HANDS)
def test_recovery_stays_within_limits(hands, recoverers, drill, rng, name):
    """Targets beyond the limits (a hand bent past them, as a bad prediction may ask): the joints stop
    at the limits."""
    from cordex_warp.training.recovery import hand_object_distances

    hand, rec = hands[name], recoverers[name]
    obj = drill[2]
    rp, rq, _ = grasps_near(hand, obj, 8, rng)
    span = hand.upper - hand.lower
    q = hand.lower + span * rng.uniform(-0.3, 1.3, (8, hand.dof))
    R, T = hand.fk_numpy(rp, rq, q)  # fk_numpy itself does not clamp
    x = np.einsum("npij,pj->npi", R[:, rec.cloud.link], rec.cloud.local) + T[:, rec.cloud.link]
    D = np.linalg.norm(x[:, :, None] - obj[None, None], axis=-1)
    out = rec(obj, D)
    assert np.all(out["q"] >= hand.lower) and np.all(out["q"] <= hand.upper)
    assert np.all(np.isfinite(out["root_pos"])) and np.all(np.isfinite(out["residual_mm"]))
    inside = np.all((q >= hand.lower) & (q <= hand.upper), axis=1)
    assert (hand_object_distances(rec.cloud, hand, out["root_pos"], out["root_quat"], out["q"], obj) >= 0).all()
    assert np.all(out["residual_mm"][~inside] > 0)


# ---------------------------------------------------------------------------------------------- grasp sets
@pytest.mark.parametrize("name", HANDS)
def test_recovered_grasp_set_loads_back(hands, recoverers, drill, rng, tmp_path, name):
    from cordex_warp.grasps import GraspSet
    from cordex_warp.npz_io import sha256_file
    from cordex_warp.training.recovery import write_recovered_grasps

    hand, rec = hands[name], recoverers[name]
    asset, path, obj = drill
    out, *_ = recover(rec, hand, obj, rng, n=4)
    dst = str(tmp_path / "recovered.npz")
    write_recovered_grasps(dst, hand, out, path)
    gs = GraspSet.load(dst)
    assert gs.hand == name and len(gs) == 4 and gs.object_ids == [asset.name]
    o = gs.meta["objects"][0]
    assert o["path"] == path and o["sha256"] == sha256_file(path) and gs.meta["hand_source"] == "builtin"
    assert gs.meta["actuated"] == list(hand.actuated) and gs.meta["stage"] == "recovery"
    np.testing.assert_allclose(gs.arrays["q"], out["q"])
    np.testing.assert_allclose(gs.arrays["q_full"], hand.full_q(out["q"]))
    np.testing.assert_allclose(gs.arrays["root_quat"], out["root_quat"])
    assert gs.within_limits(hand, dst) is gs
    hp = gs.arrays["hand_point"]
    assert hp.shape == (4, len(hand.fingers)) and np.all(hp >= 0) and np.all(hp < len(hand.points))
    assert np.all(hand.points.finger[hp] == np.arange(len(hand.fingers)))
    assert np.all(gs.arrays["object_candidate"] == -1) and np.all(np.isnan(gs.arrays["target_distance"]))
    assert np.all(np.isfinite(gs.arrays["contact_distance"])) and np.all(gs.arrays["penetration"] >= 0)
    assert len(gs.of_object(asset.name)) == 4
    with pytest.raises(CordexError, match="grasp sets are .npz|must end in .npz"):
        write_recovered_grasps(str(tmp_path / "recovered.json"), hand, out, path)
    with pytest.raises(CordexError, match="no such object file"):
        write_recovered_grasps(dst, hand, out, str(tmp_path / "missing.usda"))


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_input_names_the_input(hands, recoverers, drill, rng):
    from cordex_warp.training.recovery import hand_object_distances

    hand, rec = hands["inspire"], recoverers["inspire"]
    obj = drill[2][:64]
    rp, rq, q = grasps_near(hand, obj, 2, rng)
    D = hand_object_distances(rec.cloud, hand, rp, rq, q, obj)
    bad = D.copy()
    bad[1, 3, 5] = np.nan
    with pytest.raises(CordexError, match=r"distance matrix D: non-finite values in grasp\(s\) \[1\]"):
        rec(obj, bad)
    with pytest.raises(CordexError, match="distance matrix D: negative"):
        rec(obj, -D)
    with pytest.raises(CordexError, match=r"distance matrix D: need shape \(B, P, M\)"):
        rec(obj, D[None])
    with pytest.raises(CordexError, match="distance matrix D: has 511 hand points, the D\\(R,O\\) cloud of hand 'inspire' has 512"):
        rec(obj, D[:, :511])
    with pytest.raises(CordexError, match="distance matrix D: has 63 object points, object_points has 64"):
        rec(obj, D[:, :, :63])
    with pytest.raises(CordexError, match="object_points"):
        rec(obj[:, :2], D)
    nan_obj = obj.copy()
    nan_obj[0, 0] = np.inf
    with pytest.raises(CordexError, match="object_points: non-finite"):
        rec(nan_obj, D)
    with pytest.raises(CordexError, match="object_points: has 3 point clouds for 2"):
        rec(np.stack([obj] * 3), D)
    with pytest.raises(CordexError, match="distance matrix D: not an array of numbers"):
        rec(obj, [["a"]])
    with pytest.raises(CordexError, match="recovery result q"):
        from cordex_warp.training.recovery import recovered_grasp_set

        recovered_grasp_set(hand, {"root_pos": rp, "root_quat": rq, "q": q[:, :3]}, drill[1])
