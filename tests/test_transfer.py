"""Demonstrations and transfer: ingest against the authored truth, matchers against known motions,
transfer to a held-out object at a random pose, bad demos, the CLI and adapt's missing fingers."""

import json
import os
import shutil

import numpy as np
import pytest

from cordex_warp.errors import CordexError

HELD_OUT_SEED = 7000  # not the demos' seed, not the evaluation's


@pytest.fixture(scope="module")
def drill_demo(tmp_path_factory, device):
    from cordex_warp.demo import ingest, make_demo

    folder = str(tmp_path_factory.mktemp("demo") / "drill")
    make_demo("drill", folder, frames=10, width=192, height=192, device=device)
    return folder, ingest(folder)


def test_ingest_recovers_the_scale_and_the_authored_contacts(drill_demo):
    folder, ing = drill_demo
    truth = json.load(open(os.path.join(folder, "truth.json")))
    assert abs(ing.scale / truth["scale"] - 1) < 0.03  # the reconstruction's unknown scale, from the fingertips alone
    assert set(ing.contacts) == {"thumb", "index", "middle", "ring", "little"}
    for f, c in ing.contacts.items():
        err = np.linalg.norm(c["position"] - np.array(truth["contacts"][f]["position_demo"]))
        assert err < 0.008, (f, err)  # within a fingertip's noise of the authored point
        assert c["frames"] and c["tip_distance"] < 0.01
    again = json.load(open(os.path.join(folder, "ingested.json")))
    assert again["format"] == "cordex-demo-contacts" and again["contacts"]["index"]["frames"] == ing.contacts["index"]["frames"]


def _moved(asset, seed):
    import copy

    from cordex_warp.transforms import quat_to_mat

    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    R, t = quat_to_mat(q / np.linalg.norm(q)), rng.uniform(-0.2, 0.2, 3)
    out = copy.deepcopy(asset)
    out.vertices = asset.vertices @ R.T + t
    out.collision = [c @ R.T + t for c in asset.collision]
    return out, R, t


def test_transfer_finds_the_trigger_on_a_held_out_drill_at_a_random_pose(drill_demo, device):
    import trimesh

    from cordex_warp.demo import Demo, authored_contacts
    from cordex_warp.objects import generate_object
    from cordex_warp.transfer import TransferConfig, transfer_to_object

    folder, ing = drill_demo
    obj = generate_object("drill", HELD_OUT_SEED, 0)
    target, R, t = _moved(obj, 3)
    res = transfer_to_object(Demo.load(folder), ing, target, TransferConfig(), device)
    cs = res.contacts
    assert cs.source == "transfer" and "index" in cs.fingers and len(cs.fingers["index"]["confidence"]) <= 3
    func = target.region_mask("functional")
    _, d, _ = trimesh.proximity.closest_point(trimesh.Trimesh(target.vertices, target.faces[func], process=False),
                                              cs.fingers["index"]["position"])
    assert d.min() < 0.005  # a candidate on the trigger: the designated finger's region
    gt = {f: c["position"] @ R.T + t for f, c in authored_contacts(obj).items()}
    errs = [np.linalg.norm(c["position"] - gt[f], axis=1).min() for f, c in cs.fingers.items()]
    assert np.median(errs) < 0.02
    # the 3D baseline's idea would be to align shapes; this one got there through the images: every
    # candidate lies on the surface of the moved object
    _, on, _ = trimesh.proximity.closest_point(trimesh.Trimesh(target.vertices, target.faces, process=False),
                                               np.concatenate([c["position"] for c in cs.fingers.values()]))
    assert on.max() < 1e-4


def test_3d_matching_gives_one_candidate_per_finger_and_moves_with_the_object(drill_demo):
    """The paper's 3D-matching ablation (``transfer.method=3d``): one candidate per fingertip on the
    surface; shape alignment is rigid-motion equivariant, so moving the object moves its candidates
    the same way (an analytic oracle); on the demo's own object it lands near the authored contacts."""
    import trimesh

    from cordex_warp.demo import DEMO_SEED, Demo, authored_contacts
    from cordex_warp.objects import generate_object
    from cordex_warp.transfer import TransferConfig, TransferMethod, transfer_to_object

    folder, ing = drill_demo
    demo = Demo.load(folder)
    cfg = TransferConfig(method=TransferMethod.ALIGN_3D)
    obj = generate_object("drill", HELD_OUT_SEED, 0)
    target, R, t = _moved(obj, 4)
    here, there = (transfer_to_object(demo, ing, a, cfg).contacts for a in (obj, target))
    assert there.meta["method"] == "3d" and set(there.fingers) == set(ing.contacts)
    for f, c in there.fingers.items():
        assert c["position"].shape == (1, 3) and c["confidence"].tolist() == [1.0]
        np.testing.assert_allclose(c["position"], here.fingers[f]["position"] @ R.T + t, atol=1e-4)
        np.testing.assert_allclose(c["normal"], here.fingers[f]["normal"] @ R.T, atol=1e-3)
    _, on, _ = trimesh.proximity.closest_point(trimesh.Trimesh(target.vertices, target.faces, process=False),
                                               np.concatenate([c["position"] for c in there.fingers.values()]))
    assert on.max() < 1e-4
    own = generate_object("drill", DEMO_SEED, 0)
    got = transfer_to_object(demo, ing, own, cfg).contacts.fingers
    errs = [np.linalg.norm(got[f]["position"][0] - c["position"]) for f, c in authored_contacts(own).items()]
    assert np.median(errs) < 0.02, errs  # the reconstruction's points, aligned by their principal axes


def test_flow_matcher_recovers_a_known_image_motion():
    import cv2

    from cordex_warp.objects import generate_object
    from cordex_warp.render import Renderer, sphere_views
    from cordex_warp.transfer import FlowMatcher, SiftMatcher

    a = generate_object("hammer", 0, 0)
    out = Renderer([a], "cpu").render(sphere_views(0, 0.5, 1, 160, 160, 45.0))
    img = np.clip(out["rgb"].numpy()[0] * 255, 0, 255).astype(np.uint8)
    mask = out["mask"].numpy()[0] > 0
    A = np.array([[np.cos(0.2), -np.sin(0.2), 6.0], [np.sin(0.2), np.cos(0.2), -4.0]])  # a turn and a shift of the image
    img1 = cv2.warpAffine(img, A, (160, 160))
    mask1 = cv2.warpAffine(mask.astype(np.uint8), A, (160, 160), flags=cv2.INTER_NEAREST) > 0
    m = FlowMatcher().match(img, mask, img1, mask1)
    assert len(m) > 200 and m.kpts0.shape == m.kpts1.shape == (len(m), 2) and np.all((m.confidence >= 0) & (m.confidence <= 1))
    want = m.kpts0 @ A[:, :2].T + A[:, 2]
    assert np.median(np.linalg.norm(m.kpts1 - want, axis=1)) < 1.5
    s = SiftMatcher().match(img, mask, img1, mask1)
    assert s.kpts0.shape == (len(s), 2)  # few keypoints on flat-shaded parts, but well-formed


def test_carry_is_exact_for_an_affine_motion():
    from cordex_warp.transfer import Matches, carry

    rng = np.random.default_rng(0)
    k0 = rng.uniform(0, 100, (50, 2)).astype(np.float32)
    A = np.array([[1.1, 0.2], [-0.1, 0.9]])
    k1 = (k0 @ A.T + [3.0, -2.0]).astype(np.float32)
    u = np.array([50.0, 40.0])
    got, conf = carry(u, Matches(k0, k1, np.ones(50, np.float32)), radius=40.0, min_matches=3)
    np.testing.assert_allclose(got, A @ u + [3.0, -2.0], atol=1e-3)
    assert conf == 1.0 and carry(u, Matches(k0, k1, np.ones(50, np.float32)), radius=0.1, min_matches=3) is None


def test_learned_matcher_plug_in_with_random_weights(tmp_path):
    pytest.importorskip("kornia")
    import torch

    from cordex_warp.transfer import LoftrMatcher, TransferConfig, load_matcher

    rng = np.random.default_rng(0)
    img = (rng.random((96, 96, 3)) * 255).astype(np.uint8)
    mask = np.ones((96, 96), bool)
    m = LoftrMatcher(None, random_weights=True).match(img, mask, img, mask)
    assert m.kpts0.shape == m.kpts1.shape and m.kpts0.shape[1] == 2 and m.confidence.shape == (len(m),)
    weights = str(tmp_path / "loftr.pt")
    torch.save(m_net_state(LoftrMatcher(None, random_weights=True)), weights)  # a local checkpoint, loaded by name
    assert load_matcher(TransferConfig(matcher="loftr", weights=weights)).name == "loftr"
    with pytest.raises(CordexError, match="local weights file"):
        load_matcher(TransferConfig(matcher="loftr"))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CordexError, match="not LoFTR weights"):
        load_matcher(TransferConfig(matcher="loftr", weights=str(bad)))


def m_net_state(matcher):
    return matcher.net.state_dict()


def _copy_demo(src, dst):
    shutil.copytree(src, dst)
    return str(dst)


def test_bad_demos_are_refused_naming_the_input(drill_demo, tmp_path):
    from cordex_warp.demo import ingest

    folder, _ = drill_demo
    d = _copy_demo(folder, tmp_path / "short")
    with np.load(os.path.join(d, "frames.npz")) as z:
        fr = {k: z[k] for k in z.files}
    np.savez(os.path.join(d, "frames.npz"), **{**fr, "cam_pose": fr["cam_pose"][:-1]})
    with pytest.raises(CordexError, match="cam_pose.*one per frame"):
        ingest(d)
    d = _copy_demo(folder, tmp_path / "nan")
    cp = fr["cam_pose"].copy()
    cp[2, 0] = np.nan
    np.savez(os.path.join(d, "frames.npz"), **{**fr, "cam_pose": cp})
    with pytest.raises(CordexError, match="NaN"):
        ingest(d)
    d = _copy_demo(folder, tmp_path / "blind")
    np.savez(os.path.join(d, "frames.npz"), **{**fr, "mask": np.zeros_like(fr["mask"])})
    with pytest.raises(CordexError, match="visible in any frame"):
        ingest(d)
    d = _copy_demo(folder, tmp_path / "far")
    with np.load(os.path.join(d, "hand.npz")) as z:
        kp = z["keypoints"]
    rng = np.random.default_rng(1)
    np.savez(os.path.join(d, "hand.npz"), keypoints=(kp + rng.normal(0, 0.3, kp.shape)).astype(np.float32))  # not a grasp
    with pytest.raises(CordexError, match="did not converge|no fingertip"):
        ingest(d)
    d = _copy_demo(folder, tmp_path / "nohand")
    os.remove(os.path.join(d, "hand.npz"))
    with pytest.raises(CordexError, match="hand.npz.*missing"):
        ingest(d)


def test_transfer_cli_is_resumable_and_adapt_takes_its_contacts(drill_demo, tmp_path, device):
    import subprocess
    import sys

    from cordex_warp.contacts import ContactSet

    folder, _ = drill_demo

    def cordex(*a, code=0):
        r = subprocess.run([sys.executable, "-m", "cordex_warp.cli", *map(str, a)], capture_output=True, text=True)
        assert r.returncode == code, r.stderr[-2000:]
        return r

    cordex("objects", "generate", "--category", "drill", "--count", 2, "--seed", HELD_OUT_SEED, "--out", tmp_path / "objs")
    s = json.loads(cordex("transfer", "--demo", folder, "--object", tmp_path / "objs", "--out", tmp_path / "tr", "--device", device,
                          "--views", 32, "--json").stdout)
    assert s["transferred"] == 2 and all("index" in o["fingers"] for o in s["objects"])
    again = json.loads(cordex("transfer", "--demo", folder, "--object", tmp_path / "objs", "--out", tmp_path / "tr",
                              "--device", device, "--views", 32, "--json").stdout)
    assert again["transferred"] == 0 and again["kept"] == 2
    r = cordex("transfer", "--demo", folder, "--object", tmp_path / "objs", "--out", tmp_path / "tr", "--views", 40, code=2)
    assert "transfer.views" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    c = str(tmp_path / "tr" / f"drill_s{HELD_OUT_SEED}_0000.json")
    cs = ContactSet.load(c)
    assert cs.source == "transfer" and os.path.samefile(cs.object_path, tmp_path / "objs" / f"drill_s{HELD_OUT_SEED}_0000.usda")
    obj = str(tmp_path / "objs" / f"drill_s{HELD_OUT_SEED}_0000.usda")
    g = json.loads(cordex("adapt", "--hand", "inspire", "--object", obj, "--contacts", c, "--num", 2, "--iterations", 5,
                          "--samples", 128, "--device", device, "--out", tmp_path / "g.npz", "--json").stdout)
    assert g["grasps"] == 2
    # a designated finger the transfer could not place: adapt refuses unless told to go on
    d = json.load(open(c))
    d["fingers"].pop("index")
    d["meta"]["missing"] = ["index"]
    json.dump(d, open(tmp_path / "gap.json", "w"))
    r = cordex("adapt", "--hand", "inspire", "--object", obj, "--contacts", tmp_path / "gap.json", "--num", 2, "--iterations", 5,
               "--samples", 128, "--device", device, "--out", tmp_path / "g2.npz", code=2)
    assert "designated finger(s) index" in r.stderr and "--allow-missing" in r.stderr and not os.path.exists(tmp_path / "g2.npz")
    cordex("adapt", "--hand", "inspire", "--object", obj, "--contacts", tmp_path / "gap.json", "--num", 2, "--iterations", 5,
           "--samples", 128, "--device", device, "--out", tmp_path / "g2.npz", "--allow-missing")


def test_cluster_points_largest_clusters_first_else_the_most_confident_single_points():
    from cordex_warp.transfer import TransferConfig, cluster_points

    rng = np.random.default_rng(5)
    cfg = TransferConfig()
    big = rng.normal(scale=0.001, size=(6, 3))  # a tight cluster of 6 points
    small = rng.normal(scale=0.001, size=(3, 3)) + [0.05, 0, 0]  # 3 points 5 cm away
    lone = np.array([[0.0, 0.1, 0.0]])  # noise
    P = np.concatenate([small, lone, big])
    C = np.linspace(0.1, 1.0, len(P))
    groups, single = cluster_points(P, C, cfg)
    assert not single and [sorted(g.tolist()) for g in groups] == [list(range(4, 10)), [0, 1, 2]]
    # K = 1 keeps the first of them: the first candidate of a K = 3 contacts file is what K = 1 gives (eval's ablation)
    one, _ = cluster_points(P, C, TransferConfig(clusters=1))
    assert [g.tolist() for g in one] == [groups[0].tolist()]
    # two points that agree with nothing, even at twice eps (the case of a contact seen in two frames)
    P2 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.03]])
    groups, single = cluster_points(P2, np.array([0.2, 0.7]), cfg)
    assert single and [g.tolist() for g in groups] == [[1], [0]]
    # twice eps joins points that eps alone leaves apart
    P3 = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.012]])
    groups, single = cluster_points(P3, np.array([0.5, 0.5]), cfg)
    assert not single and [sorted(g.tolist()) for g in groups] == [[0, 1]]
    # by default (min_cluster_fraction 0.25) a cluster of 2 beside one of 12 is an outlier, one of 3 is kept;
    # with 0 both are (the three largest, whatever their size)
    far = rng.normal(scale=0.001, size=(12, 3))
    P4 = np.concatenate([far, far[:2] + [0.05, 0, 0], far[:3] + [0, 0.05, 0]])
    groups, _ = cluster_points(P4, np.ones(len(P4)), cfg)
    assert [sorted(g.tolist()) for g in groups] == [list(range(12)), [14, 15, 16]]
    groups, _ = cluster_points(P4, np.ones(len(P4)), TransferConfig(min_cluster_fraction=0.0))
    assert [sorted(g.tolist()) for g in groups] == [list(range(12)), [14, 15, 16], [12, 13]]


def test_spray_bottle_trigger_candidates_without_the_small_outlier_clusters(tmp_path, device):
    """The built-in spray-bottle demo on its category's default object: by default every index and middle
    candidate lies on the trigger; keeping the three largest clusters whatever their size (0) adds the
    two-point clusters 4 cm off it, the targets the adaptation used to pick (benchmarks/NOTES_transfer.md)."""
    import trimesh

    from cordex_warp.demo import Demo, ingest, make_demo
    from cordex_warp.objects import generate_object
    from cordex_warp.transfer import TransferConfig, transfer_to_object

    folder = str(tmp_path / "spray_bottle")
    make_demo("spray_bottle", folder, device=device)
    ing = ingest(folder)
    obj = generate_object("spray_bottle", 0, 0)
    trigger = trimesh.Trimesh(obj.vertices, obj.faces[obj.region_mask("functional")], process=False)

    def off_trigger(cfg):
        cs = transfer_to_object(Demo.load(folder), ing, obj, cfg, device).contacts
        return {f: trimesh.proximity.closest_point(trigger, cs.fingers[f]["position"])[1] for f in ("index", "middle")}

    d = off_trigger(TransferConfig())
    assert all(v.max() < 0.005 for v in d.values()), d
    d0 = off_trigger(TransferConfig(min_cluster_fraction=0.0))
    assert d0["index"].min() < 0.005 and d0["index"].max() > 0.03, d0
