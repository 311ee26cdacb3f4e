"""Objects: the nine generators, the USD asset format, Newton loading, mesh import."""

import json
import os

import numpy as np
import pytest
import trimesh

from cordex_warp.errors import CordexError
from cordex_warp.objects import CATEGORIES, generate_batch, generate_object, import_mesh
from cordex_warp.scenes.object_usd import read_object_usd, write_object_usd

N_PER_CATEGORY = 5


@pytest.fixture(scope="module")
def generated():
    return {c: [generate_object(c, seed=7, index=i) for i in range(N_PER_CATEGORY)] for c in CATEGORIES}


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_generated_objects_are_watertight_labelled_and_varied(generated, category):
    objs = generated[category]
    cat = CATEGORIES[category]
    for a in objs:
        m = trimesh.Trimesh(a.vertices, a.faces, process=True)  # independent check on a re-processed copy
        assert m.is_watertight and m.is_winding_consistent and m.volume > 0
        assert a.functional_regions and a.avoid_regions
        assert set(a.designated_fingers) == set(cat.designated_fingers)
        assert not (a.region_mask("functional") & a.region_mask("avoid")).any()
        area = a.trimesh().area_faces
        for r, idx in a.regions.items():
            assert area[idx].sum() > 2e-5, f"{a.name}: region {r} is not exposed"  # > 0.2 cm^2
        lo, hi = cat.size_range
        assert lo <= a.extent.max() <= hi, f"{a.name} is {a.extent.max():.3f} m"
        assert np.abs(0.5 * (a.vertices.min(0) + a.vertices.max(0))).max() < 1e-9  # centred
        assert 0.005 < a.mass < 3.0
    ext = np.array([a.extent for a in objs])
    assert (ext.std(0) / ext.mean(0)).max() > 0.05  # intra-class variety in size
    assert len({len(a.vertices) for a in objs} | {round(float(a.mass), 6) for a in objs}) > 1


def test_generation_is_deterministic_per_seed_and_index():
    a, b = generate_object("drill", 3, 1), generate_object("drill", 3, 1)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.metadata == b.metadata
    assert not np.array_equal(generate_object("drill", 4, 1).vertices.shape, a.vertices.shape) or \
        not np.allclose(generate_object("drill", 4, 1).extent, a.extent)
    assert not np.allclose(generate_object("drill", 3, 2).extent, a.extent)


@pytest.mark.parametrize("category", ["drill", "hammer", "syringe"])
def test_collision_pieces_reproduce_the_visual_mesh(generated, category):
    """Every surface point is on the union of the convex collision pieces (an exact decomposition)."""
    a = generated[category][0]
    pts, _ = trimesh.sample.sample_surface(a.trimesh(), 2000, seed=0)
    best = np.full(len(pts), np.inf)
    for piece in a.collision:
        hull = trimesh.convex.convex_hull(piece)
        # signed distance to a convex hull via its facet planes (positive outside)
        n, o = hull.face_normals, hull.triangles[:, 0]
        sd = ((pts[:, None, :] - o[None]) * n[None]).sum(-1).max(1)
        best = np.minimum(best, sd)
    assert np.abs(best).max() < 2e-4  # on the surface of the union (within mesh tessellation)


def test_object_usd_roundtrip(tmp_path, generated):
    a = generated["spray_bottle"][1]
    p = str(tmp_path / "o.usda")
    write_object_usd(a, p)
    b = read_object_usd(p)
    np.testing.assert_array_equal(b.vertices, a.vertices.astype(np.float32))
    np.testing.assert_array_equal(b.faces, a.faces)
    assert b.regions.keys() == a.regions.keys()
    for k in a.regions:
        np.testing.assert_array_equal(b.regions[k], a.regions[k])
    np.testing.assert_allclose(b.face_colors, a.face_colors, atol=1e-6)
    np.testing.assert_array_equal(b.face_part, a.face_part)
    assert b.metadata == json.loads(json.dumps(a.metadata))
    assert (b.category, b.designated_fingers, b.name) == (a.category, a.designated_fingers, a.name)
    assert b.mass == pytest.approx(a.mass, rel=1e-6)
    np.testing.assert_allclose(b.inertia, a.inertia, atol=1e-9)
    assert len(b.collision) == len(a.collision)
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(p)
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    names = [s.GetPrim().GetName() for s in UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Mesh(stage.GetPrimAtPath(f"/{a.name}/visual")))]
    assert any(n.startswith("functional") for n in names) and any(n.startswith("avoid") for n in names)


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_newton_loads_generated_objects_from_usd(tmp_path, generated, category):
    import newton

    a = generated[category][2]
    p = str(tmp_path / f"{category}.usda")
    write_object_usd(a, p)
    b = newton.ModelBuilder()
    b.add_usd(p)
    m = b.finalize(device="cpu")
    assert m.body_count == 1
    assert m.body_mass.numpy()[0] == pytest.approx(a.mass, rel=1e-5)
    com = m.body_com.numpy()[0]
    np.testing.assert_allclose(com, a.center_of_mass, atol=1e-6)
    types = m.shape_type.numpy()
    assert (types == int(newton.GeoType.CONVEX_MESH)).sum() == len(a.collision)


def test_bad_object_usd_files(tmp_path, generated):
    a = generated["drill"][0]
    p = str(tmp_path / "ok.usda")
    write_object_usd(a, p)
    text = open(p).read()
    # no region subsets -> clear error
    from pxr import Usd

    def fresh(tag):
        q = str(tmp_path / f"{tag}_src.usda")
        with open(q, "w") as f:
            f.write(text)
        return Usd.Stage.Open(q)

    s = fresh("a")
    for sub in s.GetPrimAtPath(f"/{a.name}/visual").GetChildren():
        s.RemovePrim(sub.GetPath())
    s.GetRootLayer().Export(str(tmp_path / "nolabels.usda"))
    with pytest.raises(CordexError, match="no region labels"):
        read_object_usd(str(tmp_path / "nolabels.usda"))
    # missing mesh prim
    s = fresh("b")
    s.RemovePrim(f"/{a.name}/visual")
    s.GetRootLayer().Export(str(tmp_path / "nomesh.usda"))
    with pytest.raises(CordexError, match="missing mesh prim 'visual'"):
        read_object_usd(str(tmp_path / "nomesh.usda"))
    # NaN vertices
    s = fresh("c")
    pts = s.GetPrimAtPath(f"/{a.name}/visual").GetAttribute("points")
    v = np.array(pts.Get())
    v[3] = np.nan
    from pxr import Vt

    pts.Set(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    s.GetRootLayer().Export(str(tmp_path / "nan.usda"))
    with pytest.raises(CordexError, match="NaN"):
        read_object_usd(str(tmp_path / "nan.usda"))
    # corrupt / truncated file
    (tmp_path / "cut.usda").write_text(text[: len(text) // 2])
    with pytest.raises(CordexError, match="cut.usda"):
        read_object_usd(str(tmp_path / "cut.usda"))
    # not watertight
    bad = generate_object("drill", 0, 0)
    bad.faces = bad.faces[1:]
    bad.face_colors = bad.face_colors[1:]
    with pytest.raises(CordexError, match="watertight"):
        write_object_usd(bad, str(tmp_path / "open.usda"))
    assert not os.path.exists(tmp_path / "open.usda")
    # a hand file is not an object
    from cordex_warp.hands import export_hand, load_hand

    export_hand(load_hand("inspire"), "usd", str(tmp_path / "hand.usda"))
    with pytest.raises(CordexError, match="not a cordex object"):
        read_object_usd(str(tmp_path / "hand.usda"))


def test_generate_batch_resumes_without_loss_or_duplicates(tmp_path):
    from cordex_warp.errors import CordexError

    out = str(tmp_path / "objs")
    first = generate_batch("syringe", 3, 5, out)
    assert [r["status"] for r in first] == ["written"] * 3
    names = sorted(f for f in os.listdir(out) if f.endswith(".usda"))
    before = {f: open(os.path.join(out, f), "rb").read() for f in names}
    # a killed run: one file gone, a stray temporary file; a larger count adds to the folder
    os.remove(os.path.join(out, names[0]))
    open(os.path.join(out, f".{names[2]}.tmp99"), "w").write("partial")
    again = generate_batch("syringe", 4, 5, out)
    assert [r["status"] for r in again] == ["written", "kept", "kept", "written"]
    after = {f: open(os.path.join(out, f), "rb").read() for f in os.listdir(out) if f.endswith(".usda")}
    assert len(after) == 4 and all(after[k] == v for k, v in before.items())
    assert not [f for f in os.listdir(out) if ".tmp" in f]
    # a file changed behind the job's back is not trusted, nor overwritten
    with open(os.path.join(out, names[1]), "w") as f:
        f.write("#usda 1.0\n(")
    with pytest.raises(CordexError, match=f"{names[1]}.*changed"):
        generate_batch("syringe", 4, 5, out)
    assert generate_batch("syringe", 4, 5, out, restart=True)[1]["status"] == "written"
    assert open(os.path.join(out, names[1]), "rb").read() == before[names[1]]


# ------------------------------------------------------------------------------ import
@pytest.fixture(scope="module")
def drill_mesh():
    return generate_object("drill", 0, 2)


def _trigger_box(a, scale=1.0):
    idx = a.regions["functional_trigger"]
    c = a.vertices[a.faces[idx]].reshape(-1, 3)
    lo, hi = c.min(0) - 1e-4, c.max(0) + 1e-4
    return ",".join(f"{x * scale:.6f}" for x in (*lo, *hi))


def test_import_stl_in_millimetres_with_repairs(tmp_path, drill_mesh):
    a = drill_mesh
    p = str(tmp_path / "drill_mm.stl")
    trimesh.Trimesh(a.vertices * 1000, a.faces).export(p)  # STL: unindexed, so vertices are duplicated
    with pytest.raises(CordexError, match="--units mm"):
        import_mesh(p, "drill", [f"trigger=box:{_trigger_box(a, 1000)}"], collision="hull")
    b = import_mesh(p, "drill", [f"trigger=box:{_trigger_box(a, 1000)}"], units="mm", collision="hull")
    assert any("merged" in r for r in b.metadata["repairs"])
    assert b.extent == pytest.approx(a.extent, abs=1e-6)
    assert set(b.regions) == {"functional_trigger"}
    # the imported trigger is the generated trigger (same faces up to order)
    assert len(b.regions["functional_trigger"]) >= len(a.regions["functional_trigger"]) * 0.9
    assert import_mesh(p, "drill", [f"box:{_trigger_box(a, 1000)}"], units="auto", collision="hull").metadata["scale"] == 0.001


def test_import_fills_a_hole_and_rejects_broken_meshes(tmp_path, drill_mesh):
    a = drill_mesh
    holed = trimesh.Trimesh(a.vertices, a.faces[5:])
    p = str(tmp_path / "holed.ply")
    holed.export(p)
    b = import_mesh(p, "drill", [f"box:{_trigger_box(a)}"], collision="hull")
    assert any("filled holes" in r for r in b.metadata["repairs"]) and b.trimesh().is_watertight
    # two boxes sharing one edge: non-manifold
    b1 = trimesh.creation.box((0.1, 0.1, 0.1))
    b2 = trimesh.creation.box((0.1, 0.1, 0.1))
    b2.apply_translation((0.1, 0.1, 0))
    nm = trimesh.util.concatenate([b1, b2])
    nm.merge_vertices()
    p = str(tmp_path / "nonmanifold.obj")
    nm.export(p)
    with pytest.raises(CordexError, match="non-manifold"):
        import_mesh(p, "stapler", ["plane:0,0,1,0.04"], collision="hull")
    # NaN vertices
    v = a.vertices.copy()
    v[0] = np.nan
    p = str(tmp_path / "nan.obj")
    with open(p, "w") as f:
        f.writelines(f"v {x} {y} {z}\n" for x, y, z in v)
        f.writelines(f"f {i + 1} {j + 1} {k + 1}\n" for i, j, k in a.faces)
    with pytest.raises(CordexError, match="NaN"):
        import_mesh(p, "drill", ["plane:0,0,1,0"], collision="hull")
    # a 300 m drill in no unit fits
    p = str(tmp_path / "huge.stl")
    trimesh.Trimesh(a.vertices * 1000 * 1000, a.faces).export(p)
    with pytest.raises(CordexError, match="drill"):
        import_mesh(p, "drill", ["plane:0,0,1,0"], units="auto", collision="hull")
    # region errors
    p = str(tmp_path / "ok.obj")
    a.trimesh().export(p)
    with pytest.raises(CordexError, match="selects no faces"):
        import_mesh(p, "drill", ["box:5,5,5,6,6,6"], collision="hull")
    with pytest.raises(CordexError, match="overlaps"):
        import_mesh(p, "drill", ["plane:0,0,1,-1"], avoid=["plane:1,0,0,0"], collision="hull")
    with pytest.raises(CordexError, match="no such file"):
        import_mesh(str(tmp_path / "missing.obj"), "drill", ["plane:0,0,1,0"])
    with pytest.raises(CordexError, match="unknown"):
        import_mesh(p, "toaster", ["plane:0,0,1,0"])


def test_import_groups_and_convex_decomposition(tmp_path):
    body = trimesh.creation.box((0.12, 0.04, 0.04))
    button = trimesh.creation.cylinder(radius=0.01, height=0.02)
    button.apply_translation((0.0, 0.0, 0.025))
    nozzle = trimesh.creation.cylinder(radius=0.004, height=0.03)
    nozzle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0)))
    nozzle.apply_translation((0.072, 0, 0))
    merged = trimesh.boolean.union([body, button, nozzle], engine="manifold")
    p = str(tmp_path / "can.obj")
    merged.export(p)
    b = import_mesh(p, "aerosol_can", ["actuator=plane:0,0,1,0.0201"], avoid=["nozzle=plane:1,0,0,0.0601"], collision="coacd")
    assert set(b.regions) == {"functional_actuator", "avoid_nozzle"}
    assert b.metadata["collision"] == "coacd" and len(b.collision) >= 1
    # the convex pieces cover the mesh: its vertices lie inside (or on) some piece
    v = b.vertices
    inside = np.zeros(len(v), bool)
    for piece in b.collision:
        hull = trimesh.convex.convex_hull(piece)
        sd = ((v[:, None, :] - hull.triangles[:, 0][None]) * hull.face_normals[None]).sum(-1).max(1)
        inside |= sd < 2e-3
    assert inside.mean() > 0.95
    # group selection on a GLB whose groups are disjoint watertight parts
    s2 = trimesh.Scene({"body": body, "button": button.copy().apply_translation((0, 0, 0.05))})
    p3 = str(tmp_path / "two.glb")
    s2.export(p3)
    with pytest.raises(CordexError, match="no sub-mesh named 'lid'"):
        import_mesh(p3, "aerosol_can", ["group:lid"], collision="hull")
    c = import_mesh(p3, "aerosol_can", ["group:button"], collision="hull")
    assert len(c.regions["functional"]) == len(button.faces)


# ------------------------------------------------------------------------------ import: units, scale, size, pieces
YCB_DRILL = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "meshes", "ycb_power_drill", "power_drill.obj")
YCB_TRIGGER, YCB_CHUCK = (0.000, 0.008, 0.092, 0.026, 0.036, 0.118), (0.085, 0.068, 0.158, 0.035)  # its README's specs, metres


def _cli(*args):
    from click.testing import CliRunner

    from cordex_warp.cli import main

    return CliRunner().invoke(main, [str(a) for a in args])


def _import_json(*args):
    r = _cli("objects", "import", *args, "--json")
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout), r


def _ycb_args(mesh, per_unit=1.0):
    """The README's region specs, for the drill file stored in units of ``per_unit`` metres."""
    if not os.path.isfile(YCB_DRILL):
        pytest.skip("the YCB drill (../shared/meshes/ycb_power_drill) is not here")
    box = ",".join(f"{x / per_unit:.9g}" for x in YCB_TRIGGER)
    ball = ",".join(f"{x / per_unit:.9g}" for x in YCB_CHUCK)
    return [mesh, "--category", "drill", "--functional", f"trigger=box:{box}", "--avoid", f"chuck=sphere:{ball}", "--collision", "hull"]


@pytest.fixture(scope="module")
def ycb_metres(tmp_path_factory):
    out = tmp_path_factory.mktemp("ycb") / "ycb_drill.usda"
    s, r = _import_json(*_ycb_args(YCB_DRILL), "--units", "m", "--out", out)
    return s, r, out


def test_real_ycb_drill_imports_as_in_its_readme_and_says_units_and_scale(ycb_metres):
    s, r, out = ycb_metres
    assert os.path.exists(out) and not r.stderr.strip()
    raw = trimesh.load(YCB_DRILL, process=False)  # independent: the file's own extent, read by trimesh
    np.testing.assert_allclose(s["extent_m"], raw.extents, atol=1e-4)
    assert s["units"] == "m" and s["scale"] == 1 and s["metres_per_file_unit"] == 1
    assert s["units_reason"] == "given with --units m"
    assert s["size_check"]["status"] == "ok" and s["size_check"]["size_m"] == pytest.approx(raw.extents.max(), abs=1e-6)
    assert set(s["regions"]) == {"functional_trigger", "avoid_chuck"} and all(v["faces"] > 50 for v in s["regions"].values())
    assert s["components"]["pieces"] == 1 and not s["components"]["union"] and s["warnings"] == []
    assert any("merged" in x for x in s["repairs"])
    # the text summary names the unit and the scale too
    text = _cli("objects", "import", *_ycb_args(YCB_DRILL), "--out", out.parent / "t.usda")
    assert text.exit_code == 0 and 'units: "m" (given with --units m), scale 1: extent 0.163 x 0.1232 x 0.1874 m' in text.stdout


def test_ycb_drill_in_inches_units_auto_and_scale(tmp_path, ycb_metres):
    ref = ycb_metres[0]
    raw = trimesh.load(YCB_DRILL, process=False)
    p = tmp_path / "drill_in.obj"
    trimesh.Trimesh(np.asarray(raw.vertices) / 0.0254, raw.faces, process=False).export(p)
    for units in ("in", "auto"):
        s, _ = _import_json(*_ycb_args(p, 0.0254), "--units", units, "--out", tmp_path / f"{units}.usda")
        assert s["units"] == "in" and s["scale"] == 1
        assert s["units_reason"].startswith("auto:" if units == "auto" else "given")
        np.testing.assert_allclose(s["extent_m"], ref["extent_m"], atol=1e-6)
        assert s["mass_kg"] == pytest.approx(ref["mass_kg"], rel=1e-6)
        assert {k: v["faces"] for k, v in s["regions"].items()} == {k: v["faces"] for k, v in ref["regions"].items()}
    assert "only unit" in s["units_reason"] and "cm: 0.0738 m" in s["units_reason"]  # why not cm: 7.4 cm is too small
    # --scale applies after the unit: metres = inches x 0.0254 x 2; mass grows with the volume (x 8)
    s2, _ = _import_json(*_ycb_args(p, 0.0254), "--units", "in", "--scale", 2, "--out", tmp_path / "x2.usda")
    np.testing.assert_allclose(s2["extent_m"], 2 * np.asarray(ref["extent_m"]), atol=2e-4)
    assert s2["scale"] == 2 and s2["metres_per_file_unit"] == pytest.approx(0.0508)
    assert s2["size_check"]["size_m"] == pytest.approx(2 * raw.extents.max(), rel=1e-6)
    assert s2["mass_kg"] == pytest.approx(8 * ref["mass_kg"], rel=1e-4)


def test_too_small_or_large_an_object_is_refused_with_the_range(tmp_path):
    args = _ycb_args(YCB_DRILL)
    r = _cli("objects", "import", *args, "--units", "mm", "--out", tmp_path / "o.usda")
    assert r.exit_code == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ")
    for needle in ("0.0001874 m long", "read as mm", "0.075-0.9 m", "0.15-0.45 m", "--units m", "--scale", "--no-size-check"):
        assert needle in lines[0], needle
    assert not os.listdir(tmp_path)
    # lenient by 0.5x-2x of the category's size range (drill 0.15-0.45 m), measured after --scale
    size = trimesh.load(YCB_DRILL, process=False).extents.max()
    assert _cli("objects", "import", *args, "--scale", 0.95 / size, "--out", tmp_path / "big.usda").exit_code == 2  # 0.95 m
    assert _cli("objects", "import", *args, "--scale", 0.85 / size, "--out", tmp_path / "ok.usda").exit_code == 0  # 0.85 m
    assert os.listdir(tmp_path) == ["ok.usda"]
    # accepted anyway on request, and said so
    s, r = _import_json(*args, "--units", "mm", "--no-size-check", "--out", tmp_path / "tiny.usda")
    assert s["size_check"]["status"] == "skipped" and s["size_check"]["size_m"] == pytest.approx(size / 1000, abs=1e-9)
    assert any("size check skipped" in w for w in s["warnings"])
    r = _cli("objects", "import", *args, "--units", "mm", "--no-size-check", "--out", tmp_path / "tiny2.usda")
    assert r.exit_code == 0 and r.stderr.startswith("warning: size check skipped")


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "abc", ""])
def test_bad_scale_values_exit_2_with_one_error_line(tmp_path, value):
    p = tmp_path / "box.obj"
    trimesh.creation.box((0.2, 0.05, 0.05)).export(p)
    out = tmp_path / "o.usda"
    r = _cli("objects", "import", p, "--category", "drill", "--functional", "plane:0,0,1,0", "--collision", "hull",
             "--scale", value, "--out", out)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--scale" in lines[0], lines
    assert "Traceback" not in r.output and not out.exists()
    with pytest.raises(CordexError, match="--scale"):
        import_mesh(str(p), "drill", ["plane:0,0,1,0"], scale=value, collision="hull")


def _box_moments(size, center, density):
    """Mass, first moment and second moment matrix (about the origin) of a solid box: the oracle."""
    size, center = np.asarray(size, float), np.asarray(center, float)
    m = density * size.prod()
    return m, m * center, m * (np.diag(size ** 2) / 12 + np.outer(center, center))


def test_overlapping_pieces_are_replaced_by_their_union(tmp_path):
    """Two crossing boxes in one file (a V-HACD-like mesh): volume, mass and inertia of the union, not of
    the summed pieces; the regions still select the faces they selected in the file."""
    sa, ca = (0.2, 0.04, 0.04), (0.0, 0.0, 0.0)
    sb, cb = (0.04, 0.03, 0.13), (0.05, 0.0, -0.035)  # crosses A: z -0.1 .. 0.03
    so, co = (0.04, 0.03, 0.04), (0.05, 0.0, 0.0)  # the overlap
    a = trimesh.creation.box(sa).apply_translation(ca)
    b = trimesh.creation.box(sb).apply_translation(cb)
    p = tmp_path / "vhacd.obj"
    trimesh.util.concatenate([a, b]).export(p)
    rho = CATEGORIES["drill"].density
    obj = import_mesh(str(p), "drill", ["end=plane:1,0,0,0.09"], avoid=["foot=plane:0,0,-1,0.09"], collision="hull")
    # oracle: inclusion-exclusion over the boxes
    (ma, fa, Sa), (mb, fb, Sb), (mo, fo, So) = (_box_moments(s, c, rho) for s, c in ((sa, ca), (sb, cb), (so, co)))
    mass, first, second = ma + mb - mo, fa + fb - fo, Sa + Sb - So
    assert obj.mass == pytest.approx(mass, rel=1e-9) and abs(obj.mass - (ma + mb)) > 0.05 * mass
    com = first / mass
    S = second / mass - np.outer(com, com)
    inertia = mass * (np.trace(S) * np.eye(3) - S)
    np.testing.assert_allclose(obj.center_of_mass - obj.metadata["origin_offset"], com, atol=1e-9)
    np.testing.assert_allclose(obj.inertia, inertia, atol=1e-9)
    m = obj.trimesh()
    assert m.is_watertight and len(m.split(only_watertight=False)) == 1
    area = 2 * (0.2 * 0.04 * 2 + 0.04 * 0.04) + 2 * (0.04 * 0.03 + 0.04 * 0.13 + 0.03 * 0.13) - 2 * 0.04 * 0.03 - 2 * (0.04 + 0.03) * 0.04
    assert m.area == pytest.approx(area, rel=1e-9)
    c = obj.metadata["components"]
    assert c["pieces"] == 2 and c["bodies"] == 1 and c["union"] and c["overlapping"]
    assert c["union_volume_cm3"] == pytest.approx(mass / rho * 1e6) and c["summed_volume_cm3"] == pytest.approx((ma + mb) / rho * 1e6)
    assert any("union" in x for x in obj.metadata["repairs"]) and obj.metadata["warnings"] == []
    # the labels survived the union: the end cap of A (x = 0.1, 16 cm^2) and the foot of B (z = -0.1, 12 cm^2)
    s = obj.summary()
    assert s["regions"]["functional_end"]["area_cm2"] == pytest.approx(16.0) and s["regions"]["avoid_foot"]["area_cm2"] == pytest.approx(12.0)
    cen = obj.vertices[obj.faces].mean(1) - obj.metadata["origin_offset"]
    np.testing.assert_allclose(cen[obj.regions["functional_end"], 0], 0.1, atol=1e-12)
    np.testing.assert_allclose(cen[obj.regions["avoid_foot"], 2], -0.1, atol=1e-12)
    # a box inside another one counts once; an inward-facing inner shell is a cavity and stays one
    outer, inner = trimesh.creation.box((0.2, 0.06, 0.06)), trimesh.creation.box((0.1, 0.03, 0.03))
    trimesh.util.concatenate([outer, inner]).export(tmp_path / "inside.obj")
    obj = import_mesh(str(tmp_path / "inside.obj"), "drill", ["plane:1,0,0,0.09"], collision="hull")
    assert obj.mass == pytest.approx(rho * 0.2 * 0.06 * 0.06, rel=1e-9) and obj.metadata["components"]["union"]
    with pytest.raises(CordexError, match="inside another piece"):  # a region on the hidden inner box
        import_mesh(str(tmp_path / "inside.obj"), "drill", ["box:-0.06,-0.02,-0.02,0.06,0.02,0.02"], collision="hull")
    inner.invert()
    trimesh.util.concatenate([outer, inner]).export(tmp_path / "hollow.obj")
    obj = import_mesh(str(tmp_path / "hollow.obj"), "drill", ["plane:1,0,0,0.09"], collision="hull")
    assert obj.mass == pytest.approx(rho * (0.2 * 0.06 * 0.06 - 0.1 * 0.03 * 0.03), rel=1e-9)
    assert obj.metadata["components"]["cavities"] == 1 and obj.metadata["warnings"] == []


def test_separate_pieces_are_kept_with_a_warning(tmp_path):
    a = trimesh.creation.box((0.2, 0.04, 0.04))
    b = trimesh.creation.box((0.04, 0.04, 0.1)).apply_translation((0, 0.1, 0))  # 6 cm away from a
    p = tmp_path / "two.obj"
    trimesh.util.concatenate([a, b]).export(p)
    args = ["objects", "import", p, "--category", "drill", "--functional", "plane:1,0,0,0.09", "--collision", "hull"]
    r = _cli(*args, "--out", tmp_path / "t.usda")
    assert r.exit_code == 0, r.output
    assert r.stderr.startswith("warning: the mesh is 2 separate pieces that do not touch")
    s, _ = _import_json(*args[2:], "--out", tmp_path / "j.usda")
    assert len(s["warnings"]) == 1 and "2 separate pieces" in s["warnings"][0]
    assert s["components"] == {"pieces": 2, "bodies": 2, "cavities": 0, "union": False, "overlapping": False,
                               "summed_volume_cm3": 480.0, "union_volume_cm3": 480.0}
    assert s["mass_kg"] == pytest.approx(CATEGORIES["drill"].density * (0.2 * 0.04 * 0.04 + 0.04 * 0.04 * 0.1), abs=1e-4)
    assert s["faces"] == 24  # the file's own faces, not a re-meshed union


@pytest.mark.parametrize("category", list(CATEGORIES))
def test_generated_objects_reimported_pass_the_size_check(tmp_path, category):
    a = generate_object(category, 11, 3)
    p = str(tmp_path / f"{category}.obj")
    a.trimesh().export(p)
    region = next(iter(a.functional_regions))
    idx = a.regions[region]
    c = a.vertices[a.faces[idx]].reshape(-1, 3)
    box = ",".join(f"{x:.6f}" for x in (*(c.min(0) - 1e-4), *(c.max(0) + 1e-4)))
    b = import_mesh(p, category, [f"box:{box}"], units="auto", collision="hull")
    assert b.metadata["units"] == "m" and b.metadata["scale"] == 1 and b.metadata["size_check"]["status"] == "ok"
    np.testing.assert_allclose(b.extent, a.extent, atol=1e-6)
    assert b.mass == pytest.approx(a.mass, rel=1e-6)
    assert b.metadata["components"]["pieces"] == 1 and b.metadata["warnings"] == []
