"""An object as a USD rigid body (schema in docs/usd_schema.md).

Layout::

    /<object>                    Xform, PhysicsRigidBodyAPI + PhysicsMassAPI, cordex:* metadata
      /<object>/visual           Mesh: watertight triangles, per-face displayColor,
                                 primvars:cordex:partId, GeomSubsets (family "cordex:region")
                                 named functional_* / avoid_*
      /<object>/collision/piece_k  Mesh (purpose guide) with PhysicsCollisionAPI +
                                 PhysicsMeshCollisionAPI approximation "convexHull"
"""

from __future__ import annotations

import json

import numpy as np

from ..errors import CordexError
from ..objects.asset import ObjectAsset
from .usd_io import SCHEMA_VERSION, _pxr, author_inertia, default_prim, get_attr, new_stage, open_stage, save_stage, set_attr
from .usd_io import prim_name as _prim_name

REGION_FAMILY = "cordex:region"


def _define_mesh(stage, path, Gf, Vt, UsdGeom, vertices, faces):
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(vertices, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.reshape(-1), np.int32)))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
    lo, hi = vertices.min(0), vertices.max(0)
    mesh.CreateExtentAttr([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())])
    return mesh


def write_object_usd(asset: ObjectAsset, path: str):
    """Validate ``asset`` and write it to ``path`` atomically."""
    asset.validate()
    Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt = _pxr()
    stage = new_stage()
    root_path = Sdf.Path(f"/{_prim_name(asset.name)}")
    root = UsdGeom.Xform.Define(stage, root_path).GetPrim()
    stage.SetDefaultPrim(root)
    UsdPhysics.RigidBodyAPI.Apply(root)
    mass = UsdPhysics.MassAPI.Apply(root)
    mass.CreateMassAttr(float(asset.mass))
    mass.CreateCenterOfMassAttr(Gf.Vec3f(*asset.center_of_mass.tolist()))
    author_inertia(mass, asset.inertia)  # full tensor: eigenvalues + eigenvector frame
    vis = _define_mesh(stage, root_path.AppendChild("visual"), Gf, Vt, UsdGeom, asset.vertices, asset.faces)
    color = vis.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform)
    color.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(asset.face_colors, np.float32)))
    api = UsdGeom.PrimvarsAPI(vis.GetPrim())
    if asset.face_part is not None:
        pv = api.CreatePrimvar("cordex:partId", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform)
        pv.Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(asset.face_part, np.int32)))
        set_attr(vis.GetPrim(), "cordex:partNames", "StringArray", list(asset.part_names))
    for name, idx in sorted(asset.regions.items()):
        UsdGeom.Subset.CreateGeomSubset(vis, _prim_name(name), UsdGeom.Tokens.face,
                                        Vt.IntArray.FromNumpy(np.ascontiguousarray(np.sort(idx), np.int32)), REGION_FAMILY)
    UsdGeom.Subset.SetFamilyType(vis, REGION_FAMILY, UsdGeom.Tokens.nonOverlapping)
    col_path = root_path.AppendChild("collision")
    UsdGeom.Scope.Define(stage, col_path)
    import trimesh

    for k, pts in enumerate(asset.collision):
        hull = trimesh.convex.convex_hull(np.asarray(pts, np.float64))
        m = _define_mesh(stage, col_path.AppendChild(f"piece_{k}"), Gf, Vt, UsdGeom, np.asarray(hull.vertices), np.asarray(hull.faces))
        m.CreatePurposeAttr(UsdGeom.Tokens.guide)
        UsdPhysics.CollisionAPI.Apply(m.GetPrim())
        UsdPhysics.MeshCollisionAPI.Apply(m.GetPrim()).CreateApproximationAttr(UsdPhysics.Tokens.convexHull)
    set_attr(root, "cordex:kind", "String", "object")
    set_attr(root, "cordex:schemaVersion", "Int", SCHEMA_VERSION)
    set_attr(root, "cordex:name", "String", asset.name)
    set_attr(root, "cordex:category", "String", asset.category)
    set_attr(root, "cordex:designatedFingers", "TokenArray", list(asset.designated_fingers))
    set_attr(root, "cordex:metadata", "String", json.dumps(asset.metadata, sort_keys=True))
    for key in ("seed", "index"):
        if key in asset.metadata:
            set_attr(root, f"cordex:{key}", "Int", int(asset.metadata[key]))
    save_stage(stage, path)


def read_object_usd(path: str, validate: bool = True) -> ObjectAsset:
    """Read a cordex object USD file; errors name the file and prim."""
    _, _, Usd, UsdGeom, UsdPhysics, _ = _pxr()
    stage = open_stage(path)
    root = default_prim(stage, path, "object")
    where = f"{path}:{root.GetPath()}"
    vis_prim = root.GetChild("visual")
    if not vis_prim or not vis_prim.IsA(UsdGeom.Mesh):
        raise CordexError(where, "missing mesh prim 'visual'")
    vis = UsdGeom.Mesh(vis_prim)
    pts = vis.GetPointsAttr().Get()
    counts = vis.GetFaceVertexCountsAttr().Get()
    idx = vis.GetFaceVertexIndicesAttr().Get()
    if pts is None or counts is None or idx is None or len(pts) == 0:
        raise CordexError(f"{path}:{vis_prim.GetPath()}", "mesh has no points or faces")
    counts = np.asarray(counts)
    if np.any(counts != 3):
        raise CordexError(f"{path}:{vis_prim.GetPath()}", "only triangle meshes are supported")
    vertices = np.asarray(pts, np.float64)
    idx = np.asarray(idx, np.int64)
    if len(idx) != 3 * len(counts):
        raise CordexError(f"{path}:{vis_prim.GetPath()}", f"faceVertexIndices has {len(idx)} entries, but faceVertexCounts "
                                                          f"needs {3 * len(counts)} ({len(counts)} triangles)")
    faces = idx.reshape(-1, 3)
    colors = UsdGeom.PrimvarsAPI(vis_prim).GetPrimvar("displayColor")
    cvals = np.asarray(colors.Get(), np.float64) if colors and colors.HasValue() else np.full((1, 3), 0.6)
    face_colors = cvals if len(cvals) == len(faces) else np.repeat(cvals[:1], len(faces), 0)
    regions = {}
    for sub in UsdGeom.Subset.GetGeomSubsets(vis, UsdGeom.Tokens.face, REGION_FAMILY):
        regions[sub.GetPrim().GetName()] = np.asarray(sub.GetIndicesAttr().Get(), np.int64)
    if not regions:
        raise CordexError(where, f"mesh has no region labels (GeomSubsets of family '{REGION_FAMILY}')")
    part = UsdGeom.PrimvarsAPI(vis_prim).GetPrimvar("cordex:partId")
    face_part = np.asarray(part.Get(), np.int64) if part and part.HasValue() else None
    part_names = list(get_attr(vis_prim, "cordex:partNames") or [])
    if face_part is not None:
        if len(face_part) != len(faces):
            raise CordexError(f"{path}:{vis_prim.GetPath()}", f"primvars:cordex:partId has {len(face_part)} entries, but the mesh "
                                                              f"has {len(faces)} faces (one part id per face)")
        if part_names and len(face_part) and (face_part.min() < 0 or face_part.max() >= len(part_names)):
            bad = int(face_part.min() if face_part.min() < 0 else face_part.max())
            raise CordexError(f"{path}:{vis_prim.GetPath()}", f"primvars:cordex:partId holds {bad}, not an index into "
                                                              f"cordex:partNames ({len(part_names)} names)")
    collision = []
    col = root.GetChild("collision")
    for p in (col.GetChildren() if col else []):
        if p.IsA(UsdGeom.Mesh) and p.HasAPI(UsdPhysics.CollisionAPI):
            collision.append(np.asarray(UsdGeom.Mesh(p).GetPointsAttr().Get(), np.float64))
    massapi = UsdPhysics.MassAPI(root)
    mass = massapi.GetMassAttr().Get() if massapi.GetMassAttr() else None
    com = massapi.GetCenterOfMassAttr().Get() if massapi.GetCenterOfMassAttr() else None
    diag = massapi.GetDiagonalInertiaAttr().Get() if massapi.GetDiagonalInertiaAttr() else None
    axes = massapi.GetPrincipalAxesAttr().Get() if massapi.GetPrincipalAxesAttr() else None
    inertia = np.eye(3) * 1e-5
    if diag is not None and axes is not None:
        from ..transforms import quat_to_mat

        R = quat_to_mat(np.array([axes.GetReal(), *axes.GetImaginary()]))
        inertia = R @ np.diag(np.asarray(diag, np.float64)) @ R.T
    try:
        metadata = json.loads(get_attr(root, "cordex:metadata", "{}"))
    except json.JSONDecodeError:
        raise CordexError(where, "cordex:metadata is not valid JSON") from None
    asset = ObjectAsset(
        name=str(get_attr(root, "cordex:name", root.GetName())), category=str(get_attr(root, "cordex:category", "")),
        vertices=vertices, faces=faces, face_colors=face_colors, regions=regions, collision=collision,
        designated_fingers=tuple(get_attr(root, "cordex:designatedFingers") or ()),
        mass=float(mass) if mass is not None else 0.0, center_of_mass=np.asarray(com if com is not None else (0, 0, 0), np.float64),
        inertia=inertia, face_part=face_part, part_names=part_names, metadata=metadata,
    )
    return asset.validate(where) if validate else asset
