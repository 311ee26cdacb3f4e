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
