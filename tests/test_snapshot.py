"""Pictures of grasps (cordex_warp.snapshot): the object keeps its colours, the hand takes its
verdict's, the hand is where its forward kinematics put it (checked by projecting a link point),
contact-sheet tiling, the PNG written atomically, bad input."""

import os

import numpy as np
import pytest

from cordex_warp.errors import CordexError

W, H = 160, 120


@pytest.fixture(scope="module")
def drill(tmp_path_factory):
    from cordex_warp.objects import generate_object
    from cordex_warp.scenes.object_usd import write_object_usd

    asset = generate_object("drill", seed=0, index=0)
    path = str(tmp_path_factory.mktemp("objects") / f"{asset.name}.usda")
    write_object_usd(asset, path)
    return asset, path


def _grasp_file(path, h, object_path, object_id, rp, rq, q):
    from cordex_warp.grasps import pose_grasp_set

    pose_grasp_set(h, rp, rq, q, [{"id": object_id, "name": object_id, "path": object_path}]).save(str(path))
    return str(path)


def _results_file(path, grasps_path, h, success, stable, functional):
    """Verification results for ``grasps_path`` with the verdicts given (other arrays plausible)."""
    from cordex_warp.npz_io import sha256_file
    from cordex_warp.verify import FORMAT, VERSION, VerifyResults

    n, f = len(success), len(h.fingers)
    fail = ["" if s else ("unstable:+x" if not st else "not_functional:index") for s, st in zip(success, stable)]
    arrays = dict(grasp_index=np.arange(n), success=np.asarray(success, bool), stable=np.asarray(stable, bool),
                  functional=np.asarray(functional, bool), avoid_contact=np.zeros(n, bool),
                  displacement=np.where(np.asarray(stable)[:, None], 0.001, 0.05) * np.ones((n, 6)), rotation=np.zeros((n, 6)),
                  penetration=np.zeros(n), finger_distance=np.zeros((n, f)), avoid_distance=np.full(n, np.nan),
                  failure=np.array(fail), ejected=np.zeros(n, bool))
    VerifyResults({"format": FORMAT, "version": VERSION, "sha256": sha256_file(grasps_path), "hand": h.name}, arrays).save(str(path))
    return str(path)


@pytest.fixture(scope="module")
def scene(drill, hands, tmp_path_factory):
    """Three grasps of the open inspire hand beside the drill's handle (the third 4 cm lower) and
    results: success, stable but not functional, unstable."""
    h = hands["inspire"]
    asset, opath = drill
    d = tmp_path_factory.mktemp("grasps")
    rp = np.array([[0.0, -0.09, -0.02], [0.0, -0.09, -0.02], [0.0, -0.09, -0.06]])
    rq = np.tile([0.7071068, 0.7071068, 0.0, 0.0], (3, 1))  # palm (+z of the root) towards +y: the object
    q = np.tile(h.open_pose, (3, 1))
    gp = _grasp_file(d / "g.npz", h, opath, asset.name, rp, rq, q)
    res = _results_file(d / "r.npz", gp, h, [True, False, False], [True, True, False], [True, False, True])
    return h, asset, gp, res, d


def _near(img, color, tol=0.06):
    """Pixels whose chromaticity (colour over its brightest channel) is within ``tol`` of ``color``'s."""
    c = np.asarray(color, float)
    x = img.astype(float) / 255.0
    m = x.max(-1, keepdims=True)
    return (np.abs(x / np.maximum(m, 1e-6) - c / c.max()).max(-1) < tol) & (m[..., 0] > 0.15)


def _shaded(pixels, colors, ambient):
    """Per pixel (P, 3) uint8: whether it is one of ``colors`` times a shade in [ambient, 1]."""
    x = pixels.astype(float) / 255.0
    ok = np.zeros(len(x), bool)
    for c in np.unique(np.round(colors, 4), axis=0):
        s = x @ c / (c @ c)
        ok |= (s > ambient - 0.02) & (s < 1.02) & (np.abs(x - s[:, None] * c).max(1) < 0.012)
    return ok


def _cfg(**kw):
    from cordex_warp.snapshot import SnapshotConfig

    return SnapshotConfig(width=W, height=H, **kw)


# ---------------------------------------------------------------------------------------------- settings
def test_config_is_keyword_only_and_checked():
    from cordex_warp.config import to_dict
    from cordex_warp.snapshot import SnapshotConfig

    cfg = SnapshotConfig()
    assert (cfg.views, cfg.width, cfg.height, cfg.fov_deg) == (2, 320, 240, 40.0)
    assert to_dict(cfg)["pick"] == "first"
    with pytest.raises(TypeError):
        SnapshotConfig(3)
    with pytest.raises(CordexError, match="snapshot.views"):
        SnapshotConfig(views=0)
    with pytest.raises(CordexError, match="snapshot.pick"):
        SnapshotConfig(pick="worst")


# ---------------------------------------------------------------------------------------------- pictures
def test_object_keeps_its_colours_and_the_hand_takes_the_verdicts(scene, device):
    from cordex_warp.snapshot import VERDICT_COLORS, snapshot

    h, asset, gp, res, _ = scene
    for c in ("success", "unstable"):  # the test means something only if the object has none of these colours
        assert not _near((asset.face_colors * 255).astype(np.uint8)[None], VERDICT_COLORS[c]).any()
    s = snapshot(gp, res, config=_cfg(views=2), device=device)
    assert len(s.images) == 6 and s.images[0].shape == (H, W, 3) and s.images[0].dtype == np.uint8
    assert s.grasp.tolist() == [0, 0, 1, 1, 2, 2] and s.view.tolist() == [0, 1] * 3
    assert [v.split(",")[0] for v in s.verdict[::2]] == ["success", "stable", "unstable"]
    assert s.verdict[2] == "stable, not functional" and s.labels[2] == f"{asset.name} #1 stable, not functional"
    for k, img in enumerate(s.images):
        assert s.hand_mask[k].sum() > 300 and s.object_mask[k].sum() > 300  # both in view, framed
        green, red = _near(img, VERDICT_COLORS["success"]).sum(), _near(img, VERDICT_COLORS["unstable"]).sum()
        if s.grasp[k] == 0:
            assert green > 300 and red == 0
        elif s.grasp[k] == 2:
            assert red > 300 and green == 0
        else:
            assert green == 0 and red == 0
            assert _near(img, VERDICT_COLORS["stable"])[s.hand_mask[k]].mean() > 0.8
        # object pixels are the asset's face colours, shaded (Lambert + ambient 0.4)
        assert _shaded(img[s.object_mask[k]], asset.face_colors, 0.4).mean() > 0.99
    # the functional region (the trigger, its own colour) is seen from one side or the other
    trig = asset.face_colors[asset.regions["functional_trigger"][0]]
    assert any(_near(img, trig)[s.object_mask[k]].sum() > 10 for k, img in enumerate(s.images))
    # without results the hand is grey, the labels say no verdict
    grey = snapshot(gp, None, indices=[0], config=_cfg(views=1), device=device)
    assert grey.verdict == ["unverified"] and grey.labels == [f"{asset.name} #0"]
    from cordex_warp.snapshot import VERDICT_COLORS as C

    assert _near(grey.images[0], C["unverified"], tol=0.04)[grey.hand_mask[0]].mean() > 0.8


def test_hand_is_where_its_kinematics_put_it(scene, device):
    """Project the palm box's centre (root link) with render.project into each picture: the pixel
    there is the hand's, in its verdict colour, and it moves when the grasp moves down 4 cm."""
    from cordex_warp.render import project
    from cordex_warp.snapshot import VERDICT_COLORS, snapshot
    from cordex_warp.transforms import quat_to_mat

    h, asset, gp, res, _ = scene
    palm = next(g for g in h.geoms if g.link == 0 and g.kind == "box").pose.p
    s = snapshot(gp, res, indices=[0, 2], config=_cfg(views=2), device=device)
    from cordex_warp.grasps import GraspSet

    gs = GraspSet.load(gp)
    px = {}
    for k in range(len(s.images)):
        i = int(s.grasp[k])
        R, P = h.fk_numpy(gs.arrays["root_pos"][i][None], gs.arrays["root_quat"][i][None], gs.arrays["q"][i][None])
        x = R[0, 0] @ palm + P[0, 0]  # object frame
        Rc = quat_to_mat(s.cam_pose[k, 3:])
        xc = Rc.T @ (x - s.cam_pose[k, :3])
        u, v = project(xc[None], s.intrinsics[k])[0]
        col, row = int(u), int(v)
        assert 0 <= col < W and 0 <= row < H
        assert s.hand_mask[k][row, col]
        want = "success" if i == 0 else "unstable"
        assert _near(s.images[k][row - 1:row + 2, col - 1:col + 2], VERDICT_COLORS[want]).all()
        px[(i, int(s.view[k]))] = np.array([u, v])
    for j in range(2):  # the framing follows the hand, but the palm's pixel moves with it
        assert np.linalg.norm(px[(0, j)] - px[(2, j)]) > 3


def test_batched_render_matches_one_call_per_grasp(scene, device):
    from cordex_warp.snapshot import snapshot

    _, _, gp, res, _ = scene
    every = snapshot(gp, res, config=_cfg(views=2), device=device)
    split = snapshot(gp, res, config=_cfg(views=2, batch_pixels=W * H), device=device)  # one view per call
    for a, b in zip(every.images, split.images):
        np.testing.assert_array_equal(a, b)
    one = snapshot(gp, res, indices=[1], config=_cfg(views=2), device=device)
    np.testing.assert_array_equal(one.images[1], every.images[3])


def test_best_pick_orders_by_verdict(scene, device):
    from cordex_warp.snapshot import snapshot

    _, _, gp, res, _ = scene
    s = snapshot(gp, res, config=_cfg(views=1, pick="best"), device=device, limit=2)
    assert s.grasp.tolist() == [0, 1]
    s = snapshot([gp, gp], [res, res], indices=[5, 0], config=_cfg(views=1), device=device)
    assert s.file.tolist() == [1, 0] and s.grasp.tolist() == [2, 0]


# ---------------------------------------------------------------------------------------------- sheets
def test_contact_sheet_tiles_and_labels():
    from cordex_warp.snapshot import contact_sheet

    ims = [np.full((24, 32, 3), 40 * (j + 1), np.uint8) for j in range(5)]
    sheet = contact_sheet(ims, 2, None)
    assert sheet.shape == (72, 64, 3) and sheet.dtype == np.uint8
    for j in range(5):
        r, c = divmod(j, 2)
        assert (sheet[r * 24 + 12, c * 32 + 5: c * 32 + 30] == 40 * (j + 1)).all()
    assert (sheet[60, 40] == 247).all()  # the empty sixth tile is background
    labelled = contact_sheet(ims, 3, [f"#{j}" for j in range(5)])
    assert labelled.shape == (48, 96, 3)
    assert (labelled[:12, :32] != 40).any() and (labelled[16:24, 20:30] == 40).all()  # text in the corner only
    with pytest.raises(CordexError, match="picture 1"):
        contact_sheet([ims[0], np.zeros((10, 10, 3), np.uint8)], 2)
    with pytest.raises(CordexError, match="labels"):
        contact_sheet(ims, 2, ["a"])
    with pytest.raises(CordexError, match="columns"):
        contact_sheet(ims, 0)
    with pytest.raises(CordexError, match="no pictures"):
        contact_sheet([], 2)


def test_write_contact_sheet_writes_a_png_atomically(scene, device, tmp_path):
    import cv2

    from cordex_warp.snapshot import write_contact_sheet

    _, _, gp, res, _ = scene
    out = str(tmp_path / "sheet" / "g.png")
    s = write_contact_sheet(gp, out, res, views=2, width=W, height=H, device=device)
    img = cv2.imread(out)
    assert img.shape == (s["height"], s["width"], 3) and s["grasps"] == 3 and s["pictures"] == 6
    assert s["verdicts"] == {"success": 1, "stable": 1, "unstable": 1} and s["bytes"] == os.path.getsize(out)
    assert s["width"] % W == 0 and s["height"] % H == 0 and (s["width"] // W) % 2 == 0  # whole grasps to a row
    assert os.listdir(tmp_path / "sheet") == ["g.png"]  # no temporary left
    s = write_contact_sheet(gp, out, res, max_grasps=1, views=1, width=W, height=H, columns=1, device=device)
    assert (s["width"], s["height"], s["grasps"]) == (W, H, 1) and cv2.imread(out).shape == (H, W, 3)


# ---------------------------------------------------------------------------------------------- bad input
def test_joints_past_limits_refused_or_clamped(drill, hands, tmp_path, device):
    """Joint values outside the hand's limits are refused as verify, view and export-usd refuse them;
    with ``clamp`` the grasp is drawn at the limits (and a warning says so)."""
    from cordex_warp.snapshot import snapshot

    h, (asset, opath) = hands["inspire"], drill
    rp, rq = np.array([[0.0, -0.09, -0.02]]), np.array([[0.7071068, 0.7071068, 0.0, 0.0]])
    q = h.open_pose[None] + 100.0
    far = _grasp_file(tmp_path / "far.npz", h, opath, asset.name, rp, rq, q)
    at = _grasp_file(tmp_path / "at.npz", h, opath, asset.name, rp, rq, np.clip(q, h.lower, h.upper))
    with pytest.raises(CordexError, match=r"far.npz grasp 0: joint values .* outside the limits .*--clamp"):
        snapshot(far, config=_cfg(views=1), device=device)
    said = []
    clamped = snapshot(far, config=_cfg(views=1, clamp=True), device=device, warn=said.append)
    assert len(said) == 1 and "clamped the joints of 1 grasp" in said[0]
    np.testing.assert_array_equal(clamped.images[0], snapshot(at, config=_cfg(views=1), device=device).images[0])


def test_bad_input_names_it(scene, drill, hands, tmp_path, device):
    from cordex_warp.snapshot import snapshot, write_contact_sheet

    h, asset, gp, res, d = scene
    cfg = _cfg(views=1)
    missing = str(tmp_path / "none.npz")
    with pytest.raises(CordexError, match="none.npz: no such grasp set file"):
        snapshot(missing, config=cfg, device=device)
    with pytest.raises(CordexError, match="none.npz: no such verification results file"):
        snapshot(gp, missing, config=cfg, device=device)
    with pytest.raises(CordexError, match="grasp index 3: out of range"):
        snapshot(gp, res, indices=[0, 3], config=cfg, device=device)
    with pytest.raises(CordexError, match="grasp index -1"):
        snapshot(gp, res, indices=[-1], config=cfg, device=device)
    # results of another grasp set (same size, other poses)
    other = _grasp_file(tmp_path / "other.npz", h, drill[1], asset.name, np.zeros((3, 3)) + [0, -0.1, 0],
                        np.tile([1.0, 0, 0, 0], (3, 1)), np.tile(h.open_pose, (3, 1)))
    with pytest.raises(CordexError, match="r.npz: these results are of another grasp set"):
        snapshot(other, res, config=cfg, device=device)
    with pytest.raises(CordexError, match="results files for"):
        snapshot([gp, other], [res], config=cfg, device=device)
    # a grasp set whose object file is gone
    lost = _grasp_file(tmp_path / "lost.npz", h, str(tmp_path / "gone.usda"), asset.name, np.zeros((1, 3)),
                       np.array([[1.0, 0, 0, 0]]), h.open_pose[None])
    with pytest.raises(CordexError, match="lost.npz: object file of object"):
        snapshot(lost, config=cfg, device=device)
    for bad in (str(tmp_path / "sheet.jpg"), str(tmp_path / "sheet")):
        with pytest.raises(CordexError, match="must end in .png"):
            write_contact_sheet(gp, bad, res, views=1, width=W, height=H, device=device)
    with pytest.raises(CordexError, match="--max-grasps 0"):
        write_contact_sheet(gp, str(tmp_path / "s.png"), res, max_grasps=0, device=device)
    assert not os.path.exists(tmp_path / "s.png")
