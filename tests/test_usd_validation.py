"""Every USD file cordex writes passes every validator that ships with usd-core's UsdValidation.

Covered: both built-in hands (.usda and binary .usd), a generated object of every category, an
imported real scan (the YCB power drill, ../shared), and grasp scenes (with and without markers /
camera, the way `cordex export-usd` and the pipeline write them). A negative test proves the
suite is loaded and does report problems, so the positive tests cannot pass vacuously.
"""

import os

import numpy as np
import pytest

import cordex_warp  # noqa: F401  (registers Newton's USD schemas before USD's registry is first used)
from cordex_warp.objects.categories import CATEGORIES

HANDS = ("shadow", "inspire")
SCAN = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "meshes", "ycb_power_drill", "power_drill.obj")
# validators that must be registered, one per plugin that applies to cordex's files
REQUIRED = (
    "usdValidation:StageMetadataChecker", "usdValidation:CompositionErrorTest", "usdValidation:AttributeTypeMismatch",
    "usdGeomValidators:StageMetadataChecker", "usdGeomValidators:SubsetFamilies", "usdGeomValidators:SubsetParentIsImageable",
    "usdGeomValidators:EncapsulationChecker", "usdPhysicsValidators:RigidBodyChecker", "usdPhysicsValidators:ArticulationChecker",
    "usdPhysicsValidators:PhysicsJointChecker", "usdPhysicsValidators:ColliderChecker", "usdShadeValidators:SubsetsMaterialBindFamily",
    "usdUtilsValidators:MissingReferenceValidator",
)


def _all_validators():
    from pxr import UsdValidation

    return UsdValidation.ValidationRegistry().GetOrLoadAllValidators()


def _site(site) -> str:
    if site.IsProperty() and site.GetProperty():
        return str(site.GetProperty().GetPath())
    if site.IsPrim() and site.GetPrim():
        return str(site.GetPrim().GetPath())
    layer = site.GetLayer()
    return layer.identifier if layer else "<stage>"


def validate(path) -> list[str]:
    """Run the full UsdValidation suite on the stage at ``path``; one line per reported problem
    (errors, warnings and infos alike): validator, error name, type, message, sites."""
    from pxr import Usd, UsdValidation

    stage = Usd.Stage.Open(str(path))  # kept alive while the sites are read
    errors = UsdValidation.ValidationContext(_all_validators()).Validate(stage)
    out = []
    for e in errors:
        if e.HasNoError():
            continue
        v = e.GetValidator()
        vname = v.GetMetadata().name if v else "?"
        sites = ", ".join(_site(s) for s in e.GetSites()) or "-"
        out.append(f"{vname} [{e.GetName()}, {e.GetType().displayName}] {e.GetMessage()} @ {sites}")
    del stage
    return out


def _assert_valid(path):
    problems = validate(path)
    assert not problems, f"{len(problems)} UsdValidation problem(s) in {path}:\n" + "\n".join(problems[:40])


@pytest.fixture(scope="module")
def written(tmp_path_factory, hands):
    """Every kind of file cordex writes, in one folder tree: {id: path}."""
    from cordex_warp.hands import export_hand
    from cordex_warp.objects import generate_object
    from cordex_warp.scenes.grasp_scene import write_scene_of_grasp
    from cordex_warp.scenes.object_usd import write_object_usd

    d = tmp_path_factory.mktemp("usdval")
    out = {}
    for name in HANDS:
        for ext in ("usda", "usd"):
            p = str(d / "hands" / f"{name}.{ext}")
            export_hand(hands[name], "usd", p)
            out[f"hand-{name}.{ext}"] = p
    for cat in CATEGORIES:
        p = str(d / "objects" / f"{cat}.usda")
        write_object_usd(generate_object(cat, seed=0, index=0), p)
        out[f"object-{cat}"] = p
    if os.path.isfile(SCAN):
        from cordex_warp.objects import import_mesh

        scan = import_mesh(SCAN, "drill", ["trigger=box:0.000,0.008,0.092,0.026,0.036,0.118"],
                           ["chuck=sphere:0.085,0.068,0.158,0.035"], units="m", collision="hull")
        p = str(d / "objects" / "ycb_power_drill.usda")
        write_object_usd(scan, p)
        out["scan-ycb_power_drill"] = p
    rng = np.random.default_rng(0)
    for name in HANDS:
        h = hands[name]
        n = 2
        arrays = {"root_pos": np.array([[0.0, -0.12, 0.08], [0.05, 0.1, 0.12]]),
                  "root_quat": np.array([[0.92, 0.0, 0.38, 0.0], [0.0, 0.6, 0.0, 0.8]]),
                  "q": h.random_q(n, rng),
                  "hand_point": rng.integers(0, len(h.points.link), size=(n, len(h.fingers))).astype(np.int32)}
        obj = out.get("scan-ycb_power_drill", out["object-drill"])
        markers = {"candidates_index": (rng.normal(size=(5, 3)) * 0.05, (0.95, 0.6, 0.1))}
        p = str(d / "scenes" / f"{name}_markers.usda")  # as `cordex export-usd --contacts` writes it
        write_scene_of_grasp(p, h, out[f"hand-{name}.usda"], obj, arrays, 0, markers)
        out[f"scene-{name}-markers"] = p
        p = str(d / "scenes" / name / f"{name}_plain.usda")  # as the pipeline writes it (no markers)
        write_scene_of_grasp(p, h, out[f"hand-{name}.usd"], out["object-hammer"], arrays, 1, hand_contacts=False, camera=False)
        out[f"scene-{name}-plain"] = p
    return out


IDS = ([f"hand-{n}.{e}" for n in HANDS for e in ("usda", "usd")] + [f"object-{c}" for c in CATEGORIES]
       + ["scan-ycb_power_drill"] + [f"scene-{n}-{k}" for n in HANDS for k in ("markers", "plain")])


def test_the_whole_suite_is_registered():
    names = sorted(v.GetMetadata().name for v in _all_validators())
    missing = [n for n in REQUIRED if n not in names]
    assert not missing, f"UsdValidation plugins not loaded: {missing} (registered: {names})"
    print(f"{len(names)} validators: " + ", ".join(names))


@pytest.mark.parametrize("which", IDS)
def test_cordex_files_pass_every_usd_validator(written, which):
    if which not in written:
        pytest.skip(f"real scan not found at {os.path.normpath(SCAN)}")
    _assert_valid(written[which])


def test_hand_links_author_both_inertia_attributes_and_stay_deterministic(written, hands, tmp_path):
    from pxr import Gf, Usd, UsdPhysics

    from cordex_warp.hands import export_hand

    for name in HANDS:
        path = written[f"hand-{name}.usda"]
        stage = Usd.Stage.Open(path)
        bodies = [p for p in stage.Traverse() if p.HasAPI(UsdPhysics.RigidBodyAPI)]
        assert len(bodies) == hands[name].num_links
        for p in bodies:
            m = UsdPhysics.MassAPI(p)
            assert m.GetDiagonalInertiaAttr().HasAuthoredValue() and m.GetPrincipalAxesAttr().HasAuthoredValue()
            assert m.GetPrincipalAxesAttr().Get() == Gf.Quatf(1, 0, 0, 0)  # link_inertia is already diagonal
            assert min(m.GetDiagonalInertiaAttr().Get()) > 0
        again = str(tmp_path / f"{name}.usda")
        export_hand(hands[name], "usd", again)
        assert open(again, "rb").read() == open(path, "rb").read()


def test_principal_inertia_of_a_full_tensor_is_a_unit_quaternion_that_rebuilds_it():
    from cordex_warp.scenes.usd_io import principal_inertia
    from cordex_warp.transforms import quat_to_mat

    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.normal(size=(3, 3))
        inertia = a @ a.T + 0.1 * np.eye(3)
        diag, q = principal_inertia(inertia)
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] >= 0
        R = quat_to_mat(q)
        np.testing.assert_allclose(R @ np.diag(diag) @ R.T, inertia, atol=1e-10)
    diag, q = principal_inertia(np.array([1e-4, 2e-4, 3e-4]))
    np.testing.assert_array_equal(q, [1.0, 0, 0, 0])
    np.testing.assert_array_equal(diag, [1e-4, 2e-4, 3e-4])


def test_the_suite_reports_known_violations(tmp_path):
    """The same `validate` reports a rigid body with diagonalInertia but no principalAxes, and a
    stage without a default prim or units: the positive tests are not vacuous."""
    from pxr import Gf, Usd, UsdGeom, UsdPhysics

    path = str(tmp_path / "bad.usda")
    stage = Usd.Stage.CreateNew(path)
    body = UsdGeom.Xform.Define(stage, "/body").GetPrim()
    UsdPhysics.RigidBodyAPI.Apply(body)
    UsdPhysics.MassAPI.Apply(body).CreateDiagonalInertiaAttr(Gf.Vec3f(1e-4, 1e-4, 1e-4))
    stage.GetRootLayer().Save()
    del stage
    problems = validate(path)
    text = "\n".join(problems)
    assert any("usdPhysicsValidators:RigidBodyChecker [InertiaInvalidValues" in p and "/body" in p for p in problems), text
    assert any(p.startswith("usdValidation:StageMetadataChecker") for p in problems), text  # no default prim
    assert any(p.startswith("usdGeomValidators:StageMetadataChecker") for p in problems), text  # no metersPerUnit / upAxis
