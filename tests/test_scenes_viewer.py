"""Grasp scenes in USD (portable, Newton-loadable) and the meshcat viewer (static page, API)."""

import base64
import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
from click.testing import CliRunner

from cordex_warp.cli import main
from cordex_warp.errors import CordexError


@pytest.fixture(scope="module")
def grasp_files(tmp_path_factory, device):
    """An object, its contacts and a small Inspire grasp set on disk."""
    d = tmp_path_factory.mktemp("gs")
    r = CliRunner()
    assert r.invoke(main, ["objects", "generate", "--category", "drill", "--count", "1", "--out", str(d / "assets")]).exit_code == 0
    obj = str(d / "assets" / "drill_s0_0000.usda")
    con = str(d / "contacts.json")
    assert r.invoke(main, ["contacts", "from-regions", obj, "--out", con]).exit_code == 0
    g = str(d / "grasps.npz")
    res = r.invoke(main, ["adapt", "--hand", "inspire", "--object", obj, "--contacts", con, "--num", "3", "--iterations", "3",
                          "--samples", "64", "--device", device, "--out", g])
    assert res.exit_code == 0, res.output
    return d, obj, con, g


def _newton_link_positions(scene):
    import newton

    b = newton.ModelBuilder()
    b.add_usd(scene)
    m = b.finalize(device="cpu")
    labels = [lbl.split("/")[-1] for lbl in m.body_label]
    return labels, m.body_q.numpy()


def test_exported_scene_loads_in_newton_with_our_link_poses_and_moves_with_its_folder(grasp_files, tmp_path, hands):
    d, obj, con, g = grasp_files
    out = str(d / "scenes" / "grasp.usda")
    res = CliRunner().invoke(main, ["export-usd", "--hand", "inspire", "--object", obj, "--grasps", g, "--index", "2",
                                    "--contacts", con, "--out", out, "--json"])
    assert res.exit_code == 0, res.output
    text = open(out).read()
    assert "@../assets/drill_s0_0000.usda@" in text and "@inspire.usda@" in text
    assert str(d) not in text  # no absolute paths
    z = np.load(g)
    h = hands["inspire"]
    _, P = h.fk_numpy(z["root_pos"][2][None], z["root_quat"][2][None], z["q"][2][None])
    # move the whole folder: the scene still resolves
    moved = tmp_path / "moved"
    shutil.copytree(d, moved)
    labels, bq = _newton_link_positions(str(moved / "scenes" / "grasp.usda"))
    for i, link in enumerate(h.links):
        assert np.abs(bq[labels.index(link.name), :3] - P[0, i]).max() < 1e-5
    assert "drill_s0_0000" in labels or len(labels) == h.num_links + 1
    from pxr import Usd

    stage = Usd.Stage.Open(str(moved / "scenes" / "grasp.usda"))
    assert stage.GetPrimAtPath("/World/Hand/palm").IsValid() and stage.GetPrimAtPath("/World/Object/visual").IsValid()
    assert stage.GetPrimAtPath("/World/Markers/hand_contacts").IsValid() and stage.GetPrimAtPath("/World/Camera").IsValid()
    q = np.array(stage.GetPrimAtPath("/World/Hand").GetAttribute("cordex:q").Get())
    np.testing.assert_allclose(q, z["q"][2])


def test_export_all_and_bad_inputs(grasp_files, tmp_path):
    d, obj, con, g = grasp_files
    r = CliRunner()
    res = r.invoke(main, ["export-usd", "--hand", "inspire", "--object", obj, "--grasps", g, "--all", "--out", str(tmp_path / "all"), "--json"])
    assert res.exit_code == 0 and len(json.loads(res.stdout)["written"]) == 3
    res = r.invoke(main, ["export-usd", "--hand", "inspire", "--object", obj, "--grasps", g, "--index", "7", "--out", str(tmp_path / "x.usda")])
    assert res.exit_code == 2 and "--index 7" in res.stderr and not os.path.exists(tmp_path / "x.usda")
    res = r.invoke(main, ["export-usd", "--hand", "shadow", "--object", obj, "--grasps", g, "--out", str(tmp_path / "y.usda")])
    assert res.exit_code == 2 and "not 'shadow'" in res.stderr
    # a scene whose referenced object went missing
    scene = str(tmp_path / "s" / "grasp.usda")
    assert r.invoke(main, ["export-usd", "--hand", "inspire", "--object", obj, "--grasps", g, "--out", scene]).exit_code == 0
    os.makedirs(tmp_path / "deep" / "er")
    shutil.copy(scene, tmp_path / "deep" / "er" / "grasp.usda")  # the scene alone: its relative references break
    res = r.invoke(main, ["view", str(tmp_path / "deep" / "er" / "grasp.usda"), "--html", str(tmp_path / "v.html")])
    assert res.exit_code == 2 and "missing file" in res.stderr
    res = r.invoke(main, ["view", g, "--index", "9", "--html", str(tmp_path / "v.html")])
    assert res.exit_code == 2 and "out of range" in res.stderr
    (tmp_path / "corrupt.npz").write_bytes(b"not a zip file")
    for args in (["view", str(tmp_path / "corrupt.npz")], ["view", g, "--results", str(tmp_path / "corrupt.npz")],
                 ["export-usd", "--hand", "inspire", "--object", obj, "--grasps", str(tmp_path / "corrupt.npz"), "--out", str(tmp_path / "c.usda")]):
        res = r.invoke(main, args + (["--html", str(tmp_path / "c.html")] if args[0] == "view" else []))
        assert res.exit_code == 2 and "corrupt.npz" in res.stderr, res.output
    assert not os.path.exists(tmp_path / "c.html") and not os.path.exists(tmp_path / "c.usda")


def _commands(html: str):
    import umsgpack

    return [umsgpack.unpackb(base64.b64decode(b)) for b in re.findall(r'atob\("([A-Za-z0-9+/=]+)"\)', html)]


def test_static_html_is_self_contained_and_holds_the_geometry(grasp_files, tmp_path):
    d, obj, con, g = grasp_files
    page = str(tmp_path / "view.html")
    res = CliRunner().invoke(main, ["view", obj, "--grasps", g, "--contacts", con, "--html", page, "--json"])
    assert res.exit_code == 0, res.output
    html = open(page).read()
    assert "<script src" not in html and "http://" not in html.split("<script>")[0]
    cmds = _commands(html)
    paths = [c["path"] for c in cmds if c["type"] == "set_object"]
    assert any(p.endswith("object") for p in paths)
    assert sum("grasps/0000" in p for p in paths) > 10 and any("grasps/0002" in p for p in paths)
    assert any("contacts/index" in p for p in paths)
    obj_cmd = next(c for c in cmds if c["type"] == "set_object" and c["path"].endswith("/object"))
    geom = obj_cmd["object"]["geometries"][0]
    assert geom["type"] == "BufferGeometry" and "position" in geom["data"]["attributes"]
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no Chromium here: page structure checked only")
    log = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                          "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
                          "--disable-sync", f"--user-data-dir={tmp_path / 'chr'}", "--virtual-time-budget=4000",
                          "--enable-logging=stderr", "--v=0", f"--screenshot={tmp_path / 'shot.png'}", f"file://{page}"],
                         capture_output=True, text=True, timeout=120)
    errors = [line for line in log.stderr.splitlines() if "CONSOLE" in line and ("Uncaught" in line or "Error" in line)]
    assert not errors, errors
    assert os.path.getsize(tmp_path / "shot.png") > 2000


def test_python_api_and_recording_playback(hands, tmp_path):
    from cordex_warp.objects import generate_object
    from cordex_warp.transforms import mat_to_quat
    from cordex_warp.viewer import SceneView, show_grasps

    h = hands["shadow"]
    a = generate_object("hammer", 0, 0)
    rng = np.random.default_rng(0)
    p = show_grasps(h, a, np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), h.random_q(2, rng), ok=[True, False],
                    html=str(tmp_path / "api.html"))
    assert os.path.exists(p)
    R, P = h.fk_numpy(np.zeros((4, 3)), np.tile([1.0, 0, 0, 0], (4, 1)), h.random_q(4, rng))
    rec = {"time": np.arange(4) / 30.0, "link_pose": np.concatenate([P, mat_to_quat(R)], -1)}
    v = SceneView()
    v.add_recording(h, rec)
    anim = [c for c in v.commands if c["type"] == "set_animation"]
    assert len(anim) == 1 and len(anim[0]["animations"]) == h.num_links
    np.savez(tmp_path / "rec.npz", hand="shadow", **rec)
    res = CliRunner().invoke(main, ["view", str(tmp_path / "rec.npz"), "--html", str(tmp_path / "rec.html")])
    assert res.exit_code == 0, res.output
    with pytest.raises(CordexError, match="link_pose"):
        v.add_recording(h, {"link_pose": np.zeros((3, 2, 7))})


def test_live_server_binds_to_localhost(tmp_path):
    import urllib.request

    import psutil

    from cordex_warp import viewer
    from cordex_warp.objects import generate_object

    v = viewer.SceneView()
    v.add_object(generate_object("syringe", 0, 0))
    vis, url = v.show_live()
    try:
        assert url.startswith("http://127.0.0.1:")
        assert urllib.request.urlopen(url, timeout=10).status == 200
        proc = viewer._SERVERS[-1]
        listening = [c for c in psutil.Process(proc.pid).net_connections(kind="inet") if c.status == psutil.CONN_LISTEN]
        assert listening and all(c.laddr.ip == "127.0.0.1" for c in listening)
    finally:
        viewer._SERVERS.pop().kill()


# ------------------------------------------------------------------ pages of groups: one object, one grasp
def _visibility(cmds):
    """path -> last 'visible' value set on it by the embedded commands."""
    return {c["path"]: c["value"] for c in cmds if c["type"] == "set_property" and c["property"] == "visible"}


def _shown(vis, path):
    """Whether ``path`` is shown: neither it nor any ancestor was hidden."""
    parts = path.strip("/").split("/")
    return all(vis.get("/" + "/".join(parts[:k]), True) for k in range(1, len(parts) + 1))


def _page_data(html):
    return json.loads(re.search(r'<script type="application/json" id="cordex-data">(.*?)</script>', html, re.S).group(1))


def _bounding_sphere(vertices):
    c = 0.5 * (vertices.min(0) + vertices.max(0))
    return c, float(np.linalg.norm(vertices - c, axis=1).max())


def _world(three):  # meshcat's camera frame (y up) -> world (z up)
    x, y, z = three
    return np.array([x, -z, y])


def _render(chromium, page, tmp_path, name):
    log = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                          "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update",
                          "--disable-sync", f"--user-data-dir={tmp_path / 'chr'}", "--virtual-time-budget=4000", "--window-size=1000,700",
                          "--enable-logging=stderr", "--v=0", f"--screenshot={tmp_path / name}", f"file://{page}"],
                         capture_output=True, text=True, timeout=120)
    return [line for line in log.stderr.splitlines() if "CONSOLE" in line and ("Uncaught" in line or "Error" in line)]


def test_page_of_groups_opens_on_one_object_and_one_grasp_framed_by_the_camera(tmp_path):
    from cordex_warp.hands import load_hand
    from cordex_warp.objects import generate_object
    from cordex_warp.viewer import CAMERA_PATH, FRAME_DISTANCE, VIEW_DIR, SceneView

    h = load_hand("inspire")
    objs = [generate_object("drill", 0, 0), generate_object("hammer", 0, 1)]
    v = SceneView()
    for k, a in enumerate(objs):
        assert v.begin_group(f"{a.name} <{k}>") == k
        v.add_object(a)
        pos = np.array([[0.0, -0.12 - 0.05 * i, 0.02 * k] for i in range(3)])
        labels = None if k else ["grasp 12: verified", "failed: unstable", "grasp 3: verified"]
        v.add_grasps(h, pos, np.tile([1.0, 0, 0, 0], (3, 1)), np.tile(h.open_pose, (3, 1)), ok=[True, False, True], labels=labels)
    v.end_group()
    assert [g.num_grasps for g in v.groups] == [3, 3]
    assert v.groups[0].grasp_labels[1] == "failed: unstable"
    assert v.groups[1].grasp_labels == ["grasp 0: verified", "grasp 1: failed", "grasp 2: verified"]
    for g, a in zip(v.groups, objs):
        c, r = _bounding_sphere(a.vertices)
        np.testing.assert_allclose(g.center, c, atol=1e-12)
        assert g.radius == pytest.approx(r)
    page = v.write_html(str(tmp_path / "groups.html"))
    html = open(page).read()
    # the labels (escaped in the select, JSON-escaped in the data), the panel, still no network
    assert "drill_s0_0000 &lt;0&gt;" in html and "hammer_s0_0001 &lt;1&gt;" in html
    assert 'id="cordex-panel"' in html and 'id="cx-group"' in html and 'id="cx-next"' in html and "show all grasps" in html
    assert "<script src" not in html and "http://" not in html.split("<script>")[0]
    data = _page_data(html)
    assert [g["label"] for g in data["groups"]] == ["drill_s0_0000 <0>", "hammer_s0_0001 <1>"]
    assert data["groups"][0]["labels"][0] == "grasp 12: verified" and len(data["groups"][1]["grasps"]) == 3
    cmds = _commands(html)
    # every grasp is real geometry under its group; the hidden ones hidden by visibility, nothing deleted
    objects = [c["path"] for c in cmds if c["type"] == "set_object"]
    for k in range(2):
        assert any(p == f"/groups/{k}/object" for p in objects)
        for i in range(3):
            assert sum(p.startswith(f"/groups/{k}/grasps/{i:04d}/") for p in objects) > 10
    assert not any(c["type"] == "delete" for c in cmds)
    vis = _visibility(cmds)
    assert vis["/groups/1"] is False and "/groups/0" not in vis
    for k in range(2):
        assert "/groups/%d/grasps/0000" % k not in vis
        assert vis[f"/groups/{k}/grasps/0001"] is False and vis[f"/groups/{k}/grasps/0002"] is False
    shown = {f"/groups/{k}/grasps/{i:04d}" for k in range(2) for i in range(3) if _shown(vis, f"/groups/{k}/grasps/{i:04d}")}
    assert shown == {"/groups/0/grasps/0000"}
    assert _shown(vis, "/groups/0/object") and not _shown(vis, "/groups/1/object")
    # the camera frames group 0: FRAME_DISTANCE radii from its centre along VIEW_DIR, looking at the centre
    c0, r0 = _bounding_sphere(objs[0].vertices)
    cam = [c for c in cmds if c["type"] == "set_property" and c["path"] == CAMERA_PATH and c["property"] == "position"][-1]
    eye = _world(cam["value"])
    assert np.linalg.norm(eye - c0) == pytest.approx(FRAME_DISTANCE * r0, rel=1e-6)
    np.testing.assert_allclose((eye - c0) / np.linalg.norm(eye - c0), np.array(VIEW_DIR) / np.linalg.norm(VIEW_DIR), atol=1e-9)
    target = [c for c in cmds if c["type"] == "set_target"][-1]
    np.testing.assert_allclose(_world(target["value"]), c0, atol=1e-9)
    assert cmds.index(cam) > max(i for i, c in enumerate(cmds) if c["type"] == "set_object")  # after the default camera
    # group 1's camera (sent by the panel) frames the hammer
    c1, r1 = _bounding_sphere(objs[1].vertices)
    cam1 = next(c for c in data["groups"][1]["camera"] if c.get("property") == "position")
    assert np.linalg.norm(_world(cam1["value"]) - c1) == pytest.approx(FRAME_DISTANCE * r1, rel=1e-6)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no Chromium here: page structure checked only")
    # the page runs (the panel script included), and so do its controls, clicked after load
    tail = html.rindex("</script></body>")
    clicked = tmp_path / "clicked.html"
    clicked.write_text(html[:tail] + "\n;['cx-gnext', 'cx-next', 'cx-all', 'cx-gprev'].forEach(function (b) {"
                       " document.getElementById(b).click(); });\nif (document.getElementById('cx-grasp').textContent !== 'all 3')"
                       " throw new Error('panel state ' + document.getElementById('cx-grasp').textContent);\n" + html[tail:])
    for p, name in ((page, "groups.png"), (str(clicked), "clicked.png")):
        errors = _render(chromium, p, tmp_path, name)
        assert not errors, errors
        assert os.path.getsize(tmp_path / name) > 2000


def test_page_without_groups_keeps_its_plain_behaviour(hands, tmp_path):
    from cordex_warp.objects import generate_object
    from cordex_warp.transforms import mat_to_quat
    from cordex_warp.viewer import SceneView

    h = hands["inspire"]
    a = generate_object("drill", 0, 0)
    one = SceneView()
    one.add_object(a)
    one.add_grasps(h, np.array([[0.0, -0.12, 0.0]]), np.array([[1.0, 0, 0, 0]]), h.open_pose[None])
    assert one.groups == [] and one.page_groups() == []
    html = open(one.write_html(str(tmp_path / "one.html"))).read()
    assert "cordex-panel" not in html and "cordex-data" not in html and "set_target" not in html
    assert _commands(html) == one.commands  # exactly what was added: nothing hidden, the view's own camera
    assert not any(c["type"] == "set_property" and c["property"] == "visible" for c in _commands(html))
    # several grasps without groups: a panel over the root (no object row), one grasp shown; or a plain page on request
    many = SceneView()
    many.add_object(a)
    many.add_grasps(h, np.zeros((3, 3)), np.tile([1.0, 0, 0, 0], (3, 1)), np.tile(h.open_pose, (3, 1)))
    html = open(many.write_html(str(tmp_path / "many.html"))).read()
    assert 'id="cordex-panel"' in html and '<div style="display:none">object' in html
    vis = _visibility(_commands(html))
    assert vis == {"/grasps/0001": False, "/grasps/0002": False}
    plain = open(many.write_html(str(tmp_path / "plain.html"), panel=False)).read()
    assert "cordex-panel" not in plain and _commands(plain) == many.commands
    # a recording in a group animates the nodes it drew there
    R, P = h.fk_numpy(np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), h.random_q(2, np.random.default_rng(0)))
    rec = SceneView()
    rec.begin_group("playback")
    rec.add_recording(h, {"time": np.arange(2) / 30.0, "link_pose": np.concatenate([P, mat_to_quat(R)], -1)})
    drawn = {c["path"] for c in rec.commands if c["type"] == "set_object"}
    anim = next(c for c in rec.commands if c["type"] == "set_animation")
    assert all(p.startswith("/groups/0/recording/") for p in drawn)
    animated = {x["path"] for x in anim["animations"]}
    assert all(x.startswith("/groups/0/recording/") for x in animated) and {d.rsplit("/", 1)[0] for d in drawn} <= animated
    with pytest.raises(CordexError, match="labels"):
        many.add_grasps(h, np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), np.tile(h.open_pose, (2, 1)), labels=["x"])
