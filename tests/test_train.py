"""The predictor's samples, training loop and prediction: observations paired with their verified
grasps (checked against the object's mesh), resume after a stop, `cordex train` / `cordex predict`
end to end (the predicted grasp set goes through `cordex verify`), bad checkpoints and observations."""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import trimesh

from cordex_warp.errors import CordexError

pytestmark = pytest.mark.usefixtures("one_torch_thread")

RUN_ARGS = ["--count", "2", "--category", "drill", "--category", "hammer", "--hand", "inspire", "--grasps", "4",
            "--iterations", "100", "--views", "2", "--no-newton", "--set", "split.val_fraction=0.5",
            "--set", "render.width=128", "--set", "render.height=128"]
TINY = ["--preset", "tiny", "--batch", "2", "--set", "train.hand_points=64", "--set", "samples.width=64",
        "--set", "samples.height=64", "--set", "train.val_batches=1"]


def cordex(*args, check=True):
    """The CLI in this process (kernels and imports stay warm); an exception escaping it fails the test."""
    from types import SimpleNamespace

    from click.testing import CliRunner

    from cordex_warp.cli import main

    res = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    r = SimpleNamespace(returncode=res.exit_code, stdout=res.stdout, stderr=res.stderr)
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def refused(r, *words):
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip() and not ln.startswith("warning:")]
    assert r.returncode == 2, r.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory, device):
    """A small run: two drills and two hammers (one of each held out for validation), Inspire grasps verified."""
    root = str(tmp_path_factory.mktemp("learner") / "run")
    cordex("run", "--out", root, *RUN_ARGS, "--device", device)
    return root


@pytest.fixture(scope="module")
def hand():
    from cordex_warp.hands import load_hand

    return load_hand("inspire")


@pytest.fixture(scope="module")
def cloud(hand):
    from cordex_warp.training.recovery import RecoveryConfig, hand_cloud

    return hand_cloud(hand, RecoveryConfig(num_points=64))


@pytest.fixture(scope="module")
def trained(run, tmp_path_factory, device):
    out = str(tmp_path_factory.mktemp("ckpt") / "train")
    cordex("train", "--run", run, "--hand", "inspire", "--out", out, "--steps", "3", *TINY, "--device", device)
    return out


# ------------------------------------------------------------------------------------------------ samples
@pytest.mark.parametrize("source", ["render", "dataset"])
def test_samples_pair_each_observation_with_a_verified_grasp_in_the_camera_frame(run, hand, cloud, device, source):
    from cordex_warp.grasps import GraspSet
    from cordex_warp.scenes.object_usd import read_object_usd
    from cordex_warp.training.samples import SampleConfig, make_source, verified_grasps
    from cordex_warp.transforms import pose_inv, pose_mul, quat_rotate
    from cordex_warp.verify import VerifyResults

    objs = verified_grasps(run, hand, "train")
    assert objs and all(o.split == "train" for o in objs)
    for o in objs:  # exactly the successful grasps of the run's files
        ok = VerifyResults.load(os.path.join(run, "verify", "inspire", f"{o.object_id}.npz")).arrays["success"]
        gs = GraspSet.load(os.path.join(run, "grasps", "inspire", f"{o.object_id}.npz"))
        np.testing.assert_array_equal(o.q, gs.arrays["q"][ok])
    cfg = SampleConfig(source=source, width=96, height=96, noise="none")
    src = make_source(run, hand, cloud, cfg, 256, device, "train")
    assert type(src).__name__ == {"render": "RenderedSamples", "dataset": "DatasetSamples"}[source]
    b = src.batch(0, 3)
    again, other = src.batch(0, 3), src.batch(1, 3)
    assert torch.equal(b.obs.points, again.obs.points) and torch.equal(b.hand_points, again.hand_points)
    assert not torch.equal(b.obs.points, other.obs.points)
    meshes = {o.object_id: read_object_usd(o.path).trimesh() for o in objs}
    with_normals = 0
    for i, oid in enumerate(b.object_ids):
        # observed points, taken back to the object's frame through the sample's poses, lie on the object's mesh
        cam, obj = b.cam_pose[i], b.object_pose[i]
        wp_ = quat_rotate(cam[3:], b.obs.points[i].cpu().double().numpy()) + cam[:3]
        ip, iq = pose_inv(obj[:3], obj[3:])
        local = quat_rotate(iq, wp_) + ip
        _, dist, tri = trimesh.proximity.closest_point(meshes[oid], local)
        assert np.median(dist) < (2e-4 if source == "render" else 4e-3), np.median(dist)
        # depth-estimated normals agree with the mesh's (turned into the camera frame)
        n = b.obs.normals[i].cpu().double().numpy()
        has = np.linalg.norm(n, axis=1) > 0.5
        cq_inv = pose_inv(cam[:3], cam[3:])[1]
        mesh_n = quat_rotate(cq_inv, quat_rotate(obj[3:], meshes[oid].face_normals[tri]))
        cos = np.abs((n[has] * mesh_n[has]).sum(1))
        if has.sum() >= 20:  # a far object in a small image may be too thin for central differences
            assert np.median(cos) > 0.9, np.median(cos)
            with_normals += 1
        # the hand cloud is the grasp's, moved with the object into the camera frame
        rp, rq = pose_mul(*pose_inv(cam[:3], cam[3:]), obj[:3], obj[3:])  # the object's pose in the camera frame
        k = [j for j, o in enumerate(objs) if o.object_id == oid][0]
        world = cloud.world(hand, objs[k].root_pos, objs[k].root_quat, objs[k].q)  # (K, P, 3) object frame
        mine = quat_rotate(rq, world) + rp
        err = np.linalg.norm(mine - b.hand_points[i].cpu().double().numpy()[None], axis=-1).mean(-1)
        assert err.min() < 1e-5, err
    assert with_normals >= 1


def test_observations_from_images_back_project_and_check_their_input():
    from cordex_warp.training.samples import observation_from_images

    H, W, z = 24, 32, 0.5
    k = torch.tensor([[40.0, 40.0, 16.0, 12.0]])
    depth = torch.full((1, H, W), z)
    mask = torch.zeros((1, H, W), dtype=torch.int32)
    mask[0, 4:20, 6:26] = 1
    rgb = torch.zeros((1, H, W, 3), dtype=torch.uint8)
    o = observation_from_images(depth, rgb, mask, k, 100, torch.Generator().manual_seed(0))
    u, v = o.pixels % W, o.pixels // W
    assert bool(((u >= 6) & (u < 26) & (v >= 4) & (v < 20)).all())  # inside the mask only
    np.testing.assert_allclose(o.points[0, :, 0], (u[0] + 0.5 - 16) / 40 * z, atol=1e-6)  # the pinhole model
    np.testing.assert_allclose(o.points[0, :, 2], z)
    inner = (u[0] > 6) & (u[0] < 25) & (v[0] > 4) & (v[0] < 19)
    np.testing.assert_allclose(o.normals[0][inner], np.tile([0, 0, -1.0], (int(inner.sum()), 1)), atol=1e-6)  # a plane facing the camera
    assert len(torch.unique(o.pixels)) == 100  # without replacement
    few = torch.zeros_like(mask)
    few[0, 10, 10:15] = 1
    o = observation_from_images(depth, rgb, few, k, 20)
    assert len(torch.unique(o.pixels)) == 5 and o.points.shape == (1, 20, 3)  # fewer object pixels than points: repeated
    bad = depth.clone()
    bad[0, 3, 3] = float("nan")
    with pytest.raises(CordexError, match="NaN"):
        observation_from_images(bad, rgb, mask, k, 10)
    with pytest.raises(CordexError, match="no object pixel"):
        observation_from_images(depth, rgb, torch.zeros_like(mask), k, 10)
    with pytest.raises(CordexError, match="mask"):
        observation_from_images(depth, rgb, mask[:, :10], k, 10)


# ------------------------------------------------------------------------------------------------ training
def _train_rows(path):
    with open(path, newline="") as f:
        return [{k: r[k] for k in ("step", "total", "distance", "kl", "pose", "penetration", "importance", "d_err_mm")}
                for r in csv.DictReader(f) if r["split"] == "train"]


def test_a_resumed_training_equals_an_uninterrupted_one(run, tmp_path, device, on_cpu):
    from cordex_warp.training.train import load_checkpoint

    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    cordex("train", "--run", run, "--hand", "inspire", "--out", a, "--steps", "4", *TINY, "--device", device)
    cordex("train", "--run", run, "--hand", "inspire", "--out", b, "--steps", "2", *TINY, "--device", device)
    r = cordex("train", "--run", run, "--hand", "inspire", "--out", b, "--steps", "4", *TINY, "--device", device, "--json")
    assert '"steps_this_run": 2' in r.stdout
    ca, cb = load_checkpoint(os.path.join(a, "last.pt")), load_checkpoint(os.path.join(b, "last.pt"))
    assert ca["step"] == cb["step"] == 4
    if on_cpu:
        for key in ca["model"]:
            assert torch.equal(ca["model"][key], cb["model"][key]), key
        assert _train_rows(os.path.join(a, "log.csv")) == _train_rows(os.path.join(b, "log.csv"))
    for name in ("best.pt", "log.csv", "loss.png", "train.json"):
        assert os.path.getsize(os.path.join(b, name)) > 0
    assert open(os.path.join(b, "loss.png"), "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert "optimizer" not in load_checkpoint(os.path.join(b, "best.pt"))  # best.pt: weights only
    # a time limit stops with a checkpoint, to be resumed (the limit is not a setting that must match)
    r = cordex("train", "--run", run, "--hand", "inspire", "--out", b, "--steps", "10", *TINY, "--set", "train.max_seconds=0.001",
               "--device", device, "--json")
    assert '"steps_this_run": 1' in r.stdout and '"finished": false' in r.stdout
    assert load_checkpoint(os.path.join(b, "last.pt"))["step"] == 5
    # the same folder with other settings is refused, naming the setting
    refused(cordex("train", "--run", run, "--hand", "inspire", "--out", b, "--steps", "5", *TINY, "--lr", "0.001", check=False),
            "train.lr", "--restart")
    refused(cordex("train", "--run", run, "--hand", "shadow", "--out", str(tmp_path / "c"), *TINY, check=False), "shadow")


# ------------------------------------------------------------------------------------------------ predict
def test_predicted_grasps_go_through_verify_unchanged(run, trained, tmp_path, device):
    from cordex_warp.grasps import GraspSet
    from cordex_warp.training.predict import read_observation, write_observation

    obj = os.path.join(run, "objects", "drill", "drill_s0_0000.usda")
    ck = os.path.join(trained, "best.pt")
    g1, obs = str(tmp_path / "g1.npz"), str(tmp_path / "obs.npz")
    r = cordex("predict", "--checkpoint", ck, "--object", obj, "--pose", "0.1,0,0.05,0.7071,0,0,0.7071", "--num", "3",
               "--out", g1, "--save-observation", obs, "--width", "64", "--height", "64", "--device", device)
    assert "predicted 3 inspire grasps on drill_s0_0000.usda" in r.stdout
    gs = GraspSet.load(g1)
    assert len(gs) == 3 and gs.hand == "inspire" and gs.object_ids == ["drill_s0_0000"] and gs.meta["stage"] == "predict"
    # the saved observation gives the same grasps (its object and poses ride with it)
    g2 = str(tmp_path / "g2.npz")
    cordex("predict", "--checkpoint", ck, "--observation", obs, "--num", "3", "--out", g2, "--device", device)
    np.testing.assert_allclose(GraspSet.load(g2).arrays["q"], gs.arrays["q"], atol=1e-9)
    # `cordex verify` takes the predicted set as it is
    res = str(tmp_path / "r.npz")
    r = cordex("verify", g1, "--out", res, "--set", "verify.close_steps=10", "--set", "verify.push_steps=10", "--device", device)
    assert "verified 3 grasps" in r.stdout
    # without its object, an observation's grasps are written in the camera frame, and verify says why it can't
    d = read_observation(obs)
    d.pop("object")
    bare, g3 = str(tmp_path / "bare.npz"), str(tmp_path / "g3.npz")
    write_observation(bare, d)
    r = cordex("predict", "--checkpoint", ck, "--observation", bare, "--num", "2", "--out", g3, "--device", device)
    assert "in the camera frame" in r.stdout
    with np.load(g3) as z:
        assert z["root_pos"].shape == (2, 3)
    refused(cordex("verify", g3, "--out", str(tmp_path / "r3.npz"), check=False), "camera frame", "--object")


BAD_OBS = {
    "missing rgb": (lambda d: d.pop("rgb"), "lacks rgb"),
    "nan depth": (lambda d: d["depth"].__setitem__((3, 3), np.nan), "NaN"),
    "empty mask": (lambda d: d.__setitem__("mask", np.zeros_like(d["mask"])), "no object pixel"),
    "bad intrinsics": (lambda d: d.__setitem__("intrinsics", np.array([0.0, 1, 2, 3])), "intrinsics"),
    "rgb shape": (lambda d: d.__setitem__("rgb", d["rgb"][:, :5]), "rgb"),
}


def test_bad_checkpoints_and_observations_exit_2(run, trained, tmp_path, device):
    from cordex_warp.training.predict import read_observation, render_observation, write_observation
    from cordex_warp.training.train import load_checkpoint

    obj = os.path.join(run, "objects", "hammer", "hammer_s0_0000.usda")
    ck = os.path.join(trained, "best.pt")
    good = render_observation(obj, np.array([0, 0, 0, 1.0, 0, 0, 0]), width=48, height=48, device=device)
    for name, (spoil, words) in BAD_OBS.items():
        d = {k: np.array(v) if not isinstance(v, str) else v for k, v in good.items()}
        spoil(d)
        path = str(tmp_path / f"{name.replace(' ', '_')}.npz")
        np.savez(path, **{k: v for k, v in d.items() if k != "object"})
        out = str(tmp_path / "g.npz")
        refused(cordex("predict", "--checkpoint", ck, "--observation", path, "--out", out, check=False), words)
        assert not os.path.exists(out)
        with pytest.raises(CordexError):
            read_observation(path)
    obs = str(tmp_path / "obs.npz")
    write_observation(obs, good)
    out = str(tmp_path / "g.npz")
    refused(cordex("predict", "--checkpoint", ck, "--observation", obs, "--out", out, "--hand", "shadow", check=False), "shadow")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(open(ck, "rb").read()[:1000])
    refused(cordex("predict", "--checkpoint", str(corrupt), "--observation", obs, "--out", out, check=False), "not a readable checkpoint")
    ckd = load_checkpoint(ck)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    refused(cordex("predict", "--checkpoint", str(foreign), "--observation", obs, "--out", out, check=False), "not a cordex predictor")
    lacking = tmp_path / "lacking.pt"
    torch.save({k: v for k, v in ckd.items() if k != "model"}, lacking)
    refused(cordex("predict", "--checkpoint", str(lacking), "--observation", obs, "--out", out, check=False), "lacks model")
    wrong_dof = tmp_path / "dof.pt"
    torch.save({**ckd, "dof": 22}, wrong_dof)
    refused(cordex("predict", "--checkpoint", str(wrong_dof), "--observation", obs, "--out", out, check=False), "22-joint")
    refused(cordex("predict", "--checkpoint", ck, "--out", out, check=False), "--observation")
    refused(cordex("predict", "--checkpoint", ck, "--object", obj, "--pose", "1,2", "--out", out, check=False), "--pose")
    assert not os.path.exists(out)
    # a training or an evaluation refused for its run leaves no folder behind
    for cmd in (["train", "--run", str(tmp_path), "--hand", "inspire", *TINY], ["eval", "--run", str(tmp_path), "--hand", "inspire"],
                ["train", "--run", run, "--hand", "shadow", *TINY]):
        folder = str(tmp_path / "refused")
        refused(cordex(*cmd, "--out", folder, check=False), "run" if cmd[2] == str(tmp_path) else "shadow")
        assert not os.path.exists(folder)


# ------------------------------------------------------------------------------------------------ eval
def test_wilson_intervals_match_their_closed_form():
    from cordex_warp.training.evaluate import wilson

    np.testing.assert_allclose(wilson(5, 10), (0.2366, 0.7634), atol=1e-4)  # the textbook example
    np.testing.assert_allclose(wilson(0, 10), (0.0, 0.2775), atol=1e-4)
    assert wilson(0, 0) == (0.0, 1.0)


def test_eval_tables_a_checkpoint_beside_the_data_engine(run, trained, tmp_path, device):
    import json

    out = str(tmp_path / "eval")
    r = cordex("eval", "--run", run, "--hand", "inspire", "--checkpoint", os.path.join(trained, "best.pt"), "--out", out,
               "--split", "val", "--poses", "1", "--grasps", "2", "--set", "verify.close_steps=10", "--set", "verify.push_steps=10",
               "--device", device)
    assert "full" in r.stdout and "data engine" in r.stdout
    s = json.load(open(os.path.join(out, "eval.json")))
    assert s["split"] == "val" and set(s["rows"]) == {"full", "data engine"} and set(s["categories"]) == {"drill", "hammer"}
    val = [o for o, v in json.load(open(os.path.join(run, "split.json"))).items() if v == "val"]
    assert sorted(s["objects"]) == sorted(val)
    assert s["rows"]["full"]["all"]["n"] == len(val) * 2  # one observation, two grasps per object
    assert s["rows"]["data engine"]["all"]["n"] == len(val) * 4  # the run's four adapted grasps per object
    for row in s["rows"].values():
        assert row["all"]["success"] == sum(row[c]["success"] for c in s["categories"])
    from cordex_warp.verify import VerifyResults

    res = VerifyResults.load(os.path.join(out, "verify_full.npz"))
    assert int(np.sum(res.arrays["success"])) == s["rows"]["full"]["all"]["success"]
    assert "| full |" in open(os.path.join(out, "table.md")).read()
    assert open(os.path.join(out, "chart.png"), "rb").read(4) == b"\x89PNG"
    assert set(s["sheets"]["full"]) <= {"drill", "hammer"} and s["sheets"]["full"]  # pictures of the predicted grasps
    for name in s["sheets"]["full"].values():
        assert open(os.path.join(out, name), "rb").read(4) == b"\x89PNG"
    refused(cordex("eval", "--run", run, "--hand", "shadow", "--checkpoint", os.path.join(trained, "best.pt"), "--out",
                   str(tmp_path / "e2"), check=False), "shadow")


def test_eval_engine_ablations_adapt_and_verify_the_same_objects_again(run, tmp_path, device):
    """The paper's data-engine ablations as rows: contacts from 3D matching, one candidate per fingertip."""
    import json

    from cordex_warp.contacts import ContactSet

    out = str(tmp_path / "abl")
    r = cordex("eval", "--run", run, "--hand", "inspire", "--out", out, "--split", "val", "--engine-ablations",
               "--set", "verify.close_steps=10", "--set", "verify.push_steps=10", "--device", device)
    assert "engine: 3D matching" in r.stdout and "engine: one candidate" in r.stdout
    s = json.load(open(os.path.join(out, "eval.json")))
    assert list(s["rows"]) == ["data engine", "engine: 3D matching", "engine: one candidate"]
    assert s["protocol"]["engine_ablations"] is True
    for row in s["rows"].values():
        assert row["all"]["n"] == len(s["objects"]) * 4  # the run's adapt.num grasps per object, every row
        assert row["all"]["success"] <= row["all"]["stable"]
    for oid in s["objects"]:
        own = ContactSet.load(os.path.join(run, "contacts", f"{oid}.json"))
        k1 = ContactSet.load(os.path.join(out, "engine_k1", "contacts", f"{oid}.json"))
        three = ContactSet.load(os.path.join(out, "engine_3d", "contacts", f"{oid}.json"))
        assert set(k1.fingers) == set(own.fingers) and three.meta["method"] == "3d"
        for f, c in k1.fingers.items():
            np.testing.assert_array_equal(c["position"], own.fingers[f]["position"][:1])
        assert all(len(c["confidence"]) == 1 for c in three.fingers.values())
    from cordex_warp.verify import VerifyResults

    res = VerifyResults.load(os.path.join(out, "engine_3d", "verify.npz"))
    assert int(np.sum(res.arrays["success"])) == s["rows"]["engine: 3D matching"]["all"]["success"]
    assert "| engine: one candidate |" in open(os.path.join(out, "table.md")).read()
    # a run without its demos: refused before anything is written
    import shutil

    bare = str(tmp_path / "bare")
    shutil.copytree(run, bare, ignore=shutil.ignore_patterns("demos", "views", "renders", "scenes"))
    refused(cordex("eval", "--run", bare, "--hand", "inspire", "--out", str(tmp_path / "e3"), "--split", "val",
                   "--engine-ablations", check=False), "demos")
    assert not os.path.exists(tmp_path / "e3")


def test_torchrun_trains_one_model_over_several_processes(run, tmp_path):
    import json

    out = str(tmp_path / "ddp")
    torchrun = os.path.join(os.path.dirname(sys.executable), "torchrun")
    r = subprocess.run([torchrun, "--nproc_per_node", "2", "--master_port", "29533", "-m", "cordex_warp.cli", "train", "--run-dir", run,
                        "--hand", "inspire", "--out", out, "--steps", "2", *TINY, "--device", "cpu", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)  # one summary: rank 0's
    assert s["world_size"] == 2 and s["step"] == 2
    assert json.load(open(os.path.join(out, "train.json")))["world_size"] == 2


def test_refinement_brings_perturbed_grasps_back_onto_the_object(run, hand, device):
    from cordex_warp.grasps import GraspSet
    from cordex_warp.scenes.object_usd import read_object_usd
    from cordex_warp.training.refine import RefineConfig, refine_grasps

    a = GraspSet.load(os.path.join(run, "grasps", "inspire", "drill_s0_0000.npz")).arrays
    asset = read_object_usd(os.path.join(run, "objects", "drill", "drill_s0_0000.usda"))
    mesh = trimesh.Trimesh(asset.vertices, asset.faces, process=False)
    rng = np.random.default_rng(0)
    rp = a["root_pos"] + rng.normal(0, 0.008, a["root_pos"].shape)  # a prediction some millimetres off
    q = hand.clamp(a["q"] + rng.normal(0, 0.15, a["q"].shape))
    sl = hand.point_slices["contact"]

    def finger_gap(rp, rq, q):  # per grasp and finger: its contact candidate nearest to the surface (an independent measure)
        pts, _ = hand.points_numpy(rp, rq, q)
        d = np.abs(trimesh.proximity.signed_distance(mesh, pts[:, sl].reshape(-1, 3))).reshape(len(q), -1)
        fin = hand.points.finger[sl]
        return np.stack([d[:, fin == f].min(1) for f in range(len(hand.fingers))], 1)

    before = finger_gap(rp, a["root_quat"], q)
    r = refine_grasps(hand, asset, rp, a["root_quat"], q, RefineConfig(iterations=60), device)
    after = finger_gap(r["root_pos"], r["root_quat"], r["q"])
    assert np.median(after) < min(0.002, 0.5 * np.median(before)), (np.median(before), np.median(after))
    assert np.median(r["penetration"]) < 0.002
    assert np.all(r["q"] >= hand.lower - 1e-9) and np.all(r["q"] <= hand.upper + 1e-9)
