"""A real scanned mesh as a user brings it: the YCB power drill from ../shared/meshes, imported with
the region specs its README gives, adapted and verified with both hands."""

import json
import os
import re
import shlex

import numpy as np
import pytest
from click.testing import CliRunner

SCAN_DIR = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "meshes", "ycb_power_drill")
SCAN = os.path.join(SCAN_DIR, "power_drill.obj")
pytestmark = pytest.mark.skipif(not os.path.isfile(SCAN), reason="the YCB drill scan (../shared/meshes) is not here")


def readme_import_options() -> list[str]:
    """The options of the README's `cordex objects import` command (its region specs and units)."""
    with open(os.path.join(SCAN_DIR, "README.md")) as f:
        text = f.read()
    m = re.search(r"cordex objects import (.*?)--out", text.replace("\\\n", " "), re.S)
    assert m, "the scan's README has no `cordex objects import ... --out` command"
    args = shlex.split(m.group(1))
    assert args[0].endswith("power_drill.obj")
    return args[1:]


@pytest.fixture(scope="module")
def scan_usd(tmp_path_factory):
    from cordex_warp.cli import main

    out = str(tmp_path_factory.mktemp("scan") / "ycb_drill.usda")
    opts = readme_import_options()
    assert "--functional" in opts and "--avoid" in opts and "--category" in opts
    r = CliRunner().invoke(main, ["objects", "import", SCAN, *opts, "--out", out, "--json"])
    assert r.exit_code == 0, r.output
    return out, json.loads(r.stdout)


def test_far_side_agrees_with_trimesh_on_the_real_scan(scan_usd, device):
    """The Warp ray pair against trimesh's ray casting (all crossings, the second taken) on the YCB drill
    scan, from surface points along minus their normals: the same exit points where both find one."""
    import trimesh

    from cordex_warp.adapt import far_side
    from cordex_warp.geometry import ObjectBatch
    from cordex_warp.scenes.object_usd import read_object_usd

    drill_scan = read_object_usd(scan_usd[0])

    mesh = trimesh.Trimesh(drill_scan.vertices, drill_scan.faces, process=False)
    rng = np.random.default_rng(3)
    origin, face = trimesh.sample.sample_surface(mesh, 300, seed=3)
    normal = mesh.face_normals[face] + rng.normal(0, 0.2, (len(face), 3))
    P, N = far_side(ObjectBatch.from_assets([drill_scan], device, 64), 0, origin, normal)
    d = -normal / np.linalg.norm(normal, axis=1, keepdims=True)
    start = origin - 0.01 * d
    loc, ray, tri = mesh.ray.intersects_location(start, d, multiple_hits=True)
    ref = np.full_like(P, np.nan)
    for r in range(len(start)):
        t = np.sort((loc[ray == r] - start[r]) @ d[r])
        t = t[np.concatenate([[True], np.diff(t) > 1e-5])] if len(t) else t  # one crossing per edge or vertex hit
        if len(t) >= 2:
            ref[r] = start[r] + t[1] * d[r]
    both = ~np.isnan(P[:, 0]) & ~np.isnan(ref[:, 0])
    assert both.sum() > 200 and (np.isnan(P[:, 0]) == np.isnan(ref[:, 0])).mean() > 0.97
    assert np.median(np.linalg.norm(P[both] - ref[both], axis=1)) < 1e-5
    assert (np.linalg.norm(P[both] - ref[both], axis=1) < 1e-4).mean() > 0.97
    assert np.allclose(np.linalg.norm(N[both], axis=1), 1.0, atol=1e-5)


def test_the_scan_imports_in_metres_with_its_trigger_and_chuck(scan_usd):
    from cordex_warp.scenes.object_usd import read_object_usd

    path, s = scan_usd
    assert s["units"] == "m" and s["scale"] == 1 and s["size_check"]
    a = read_object_usd(path)
    assert a.category == "drill" and set(a.regions) == {"functional_trigger", "avoid_chuck"}
    # YCB's drill is about 18.7 cm long (its bounding box as stored, metres)
    assert max(a.extent) == pytest.approx(0.187, abs=0.003)
    mesh = a.trimesh()
    assert mesh.is_watertight and mesh.volume > 0
    # in the file's frame (import centres the mesh and records the shift), the trigger faces lie in the
    # README's box and the chuck faces within its sphere
    v = np.asarray(a.vertices) - np.asarray(a.metadata["origin_offset"])
    trig = v[np.asarray(a.faces)[a.regions["functional_trigger"]]].mean(1)
    assert np.all((trig >= [0.0, 0.008, 0.092]) & (trig <= [0.026, 0.036, 0.118]))
    chuck = v[np.asarray(a.faces)[a.regions["avoid_chuck"]]].mean(1)
    assert np.all(np.linalg.norm(chuck - [0.085, 0.068, 0.158], axis=1) <= 0.035)


@pytest.mark.parametrize("name", ["inspire", "shadow"])
def test_adapted_grasps_on_the_scan_touch_the_trigger_and_verify(scan_usd, hands, name, device, exported):
    """Both hands: most adapted grasps put the designated fingers on the trigger without
    interpenetrating; verification judges every grasp, flags no opened hand as holding, and never
    calls a grasp functional whose designated fingers end off the trigger."""
    from cordex_warp.adapt import AdaptConfig, Adapter, grasp_checks
    from cordex_warp.contacts import from_regions
    from cordex_warp.scenes.object_usd import read_object_usd
    from cordex_warp.verify import Verifier, VerifyConfig

    path, _ = scan_usd
    a, h = read_object_usd(path), hands[name]
    n = 6
    r = Adapter(h, [a], [from_regions(a)], device, AdaptConfig(num_samples=512, iterations=200, seed=0, allow_missing=True)).run(n)
    ok = grasp_checks(r)
    assert ok.mean() >= 0.5, (r["contact_distance"], r["penetration"])
    cfg = VerifyConfig()
    v = Verifier(h, exported[(name, "usd")], path, a, 2 * n, cfg, device)
    q_open = np.repeat(h.open_pose[None], n, 0)
    res = v.run(np.concatenate([r["root_pos"]] * 2), np.concatenate([r["root_quat"]] * 2), np.concatenate([r["q"], q_open]))
    assert not res["success"][n:].any(), res["failure"][n:]  # an opened hand holds nothing
    fingers = list(h.fingers)
    designated = [fingers.index(f) for f in a.designated_fingers if f in fingers]
    on_trigger = np.all(res["finger_distance"][:, designated] <= cfg.functional_epsilon, axis=1)
    np.testing.assert_array_equal(res["functional"], on_trigger)
    assert np.all(res["success"] <= (res["stable"] & res["functional"] & ~res["ejected"]))
    # measured wherever pushed (a non-finite displacement is a diverged simulation, counted as ejected)
    assert np.all(np.isfinite(res["displacement"][:n]) | res["ejected"][:n, None] | ~res["pushed"][:n])
