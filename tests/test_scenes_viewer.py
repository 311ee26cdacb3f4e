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
def grasp_files(tmp_path_factory):
    """An object, its contacts and a small Inspire grasp set on disk."""
    d = tmp_path_factory.mktemp("gs")
    r = CliRunner()
    assert r.invoke(main, ["objects", "generate", "--category", "drill", "--count", "1", "--out", str(d / "assets")]).exit_code == 0
    obj = str(d / "assets" / "drill_s0_0000.usda")
    con = str(d / "contacts.json")
    assert r.invoke(main, ["contacts", "from-regions", obj, "--out", con]).exit_code == 0
    g = str(d / "grasps.npz")
    res = r.invoke(main, ["adapt", "--hand", "inspire", "--object", obj, "--contacts", con, "--num", "3", "--iterations", "3",
                          "--samples", "64", "--device", "cpu", "--out", g])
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
