"""Grasp scenes: a USD stage that references a hand and an object asset and poses the hand.

Layout (all asset paths relative to the scene file, so a folder of scenes can move)::

    /World                      Xform (default prim), cordex:kind = "grasp_scene"
      /World/Object             references the object USD (its default prim); object frame = world
      /World/Hand               references the hand USD; xformOp = the grasp's root pose
        /World/Hand/<link>      translate/orient overridden with the link pose at the grasp
                                (relative to /World/Hand); joints get drive targets = the grasp's
                                joint angles (mimic joints included), cordex:q holds the DoF vector
      /World/Markers            optional: contact candidates and the hand's resolved contact points
      /World/Camera             optional: a camera looking at the object
"""

from __future__ import annotations

import math
import os

import numpy as np

from ..errors import CordexError
from ..transforms import Pose
from .usd_io import SCHEMA_VERSION, _pxr, commit_stage, new_stage_at, prim_name, set_attr


def write_grasp_scene(path: str, hand, hand_usd: str, object_usd: str, root_pos, root_quat, q,
                      markers: dict | None = None, camera: bool = True, grasp_index: int | None = None):
    """Write one posed grasp as a USD scene (see the module docstring)."""
    Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt = _pxr()
    for p in (hand_usd, object_usd):
        if not os.path.isfile(p):
            raise CordexError(p, "referenced asset does not exist")
    q = hand.check_q(q, "grasp joint angles")[0]
    root_pos = np.asarray(root_pos, np.float64).reshape(3)
    root_quat = np.asarray(root_quat, np.float64).reshape(4)
    if not (np.all(np.isfinite(root_pos)) and np.all(np.isfinite(root_quat))):
        raise CordexError("grasp root pose", "NaN or infinite values")
    folder = os.path.dirname(os.path.abspath(path))
    rel = lambda p: os.path.relpath(os.path.abspath(p), folder)  # noqa: E731
    stage, tmp = new_stage_at(path)
    try:
        world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
        stage.SetDefaultPrim(world)
        set_attr(world, "cordex:kind", "String", "grasp_scene")
        set_attr(world, "cordex:schemaVersion", "Int", SCHEMA_VERSION)
        if grasp_index is not None:
            set_attr(world, "cordex:graspIndex", "Int", int(grasp_index))
        obj = UsdGeom.Xform.Define(stage, "/World/Object").GetPrim()
        obj.GetReferences().AddReference(rel(object_usd))
        hprim = UsdGeom.Xform.Define(stage, "/World/Hand")
        hprim.GetPrim().GetReferences().AddReference(rel(hand_usd))
        hx = UsdGeom.Xformable(hprim)
        hx.ClearXformOpOrder()
        hx.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*root_pos.tolist()))
        w, x, y, z = (root_quat / np.linalg.norm(root_quat)).tolist()
        hx.AddOrientOp().Set(Gf.Quatf(w, x, y, z))
        # link poses relative to the hand root, at the grasp's joint angles
        R, P = hand.fk_numpy(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), q[None])
        for i, l in enumerate(hand.links):
            lp = stage.OverridePrim(f"/World/Hand/{prim_name(l.name)}")
            pose = Pose.from_matrix(np.block([[R[0, i], P[0, i][:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
            lp.CreateAttribute("xformOp:translate", Sdf.ValueTypeNames.Double3).Set(Gf.Vec3d(*pose.p.tolist()))
            lp.CreateAttribute("xformOp:orient", Sdf.ValueTypeNames.Quatf).Set(Gf.Quatf(*pose.q.tolist()))
        qf = hand.full_q(q[None])[0]
        for j, v in zip(hand.joints, qf):
            jp = stage.OverridePrim(f"/World/Hand/joints/{prim_name(j.name)}")
            target = math.degrees(v) if j.type == "revolute" else float(v)
            jp.CreateAttribute(f"drive:{'angular' if j.type == 'revolute' else 'linear'}:physics:targetPosition",
                               Sdf.ValueTypeNames.Float).Set(float(target))
        hand_root = stage.OverridePrim("/World/Hand")
        set_attr(hand_root, "cordex:q", "DoubleArray", np.asarray(q, np.float64))
        if markers:
            UsdGeom.Scope.Define(stage, "/World/Markers")
            for name, (pts, color) in markers.items():
                pts = np.asarray(pts, np.float64).reshape(-1, 3)
                if not len(pts):
                    continue
                m = UsdGeom.Points.Define(stage, f"/World/Markers/{prim_name(name)}")
                m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
                m.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(len(pts), 0.004, np.float32)))
                m.CreateDisplayColorAttr([Gf.Vec3f(*color)])
        if camera:
            cam = UsdGeom.Camera.Define(stage, "/World/Camera")
            eye = np.array([0.5, -0.5, 0.35])
            zc = -eye / np.linalg.norm(eye)  # USD cameras look along -Z with +Y up
            xc = np.cross(zc, [0, 0, 1.0])
            xc /= np.linalg.norm(xc)
            yc = np.cross(xc, zc)
            from ..transforms import mat_to_quat

            qc = mat_to_quat(np.stack([xc, yc, -zc], axis=1))
            cx = UsdGeom.Xformable(cam)
            cx.AddTranslateOp().Set(Gf.Vec3d(*eye.tolist()))
            cx.AddOrientOp().Set(Gf.Quatf(*qc.tolist()))
        commit_stage(stage, tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_scene_of_grasp(path: str, hand, hand_usd: str, object_usd: str, arrays: dict, i: int,
                         markers: dict | None = None, hand_contacts: bool = True, camera: bool = True):
    """Grasp ``i`` of a grasp set's ``arrays`` as a scene; with ``hand_contacts`` the hand's
    resolved contact points are added as a marker set."""
    mk = dict(markers or {})
    if hand_contacts:
        pts = hand.points_numpy(arrays["root_pos"][i][None], arrays["root_quat"][i][None], arrays["q"][i][None])[0][0]
        mk["hand_contacts"] = (pts[arrays["hand_point"][i]], (0.1, 0.4, 0.95))
    write_grasp_scene(path, hand, hand_usd, object_usd, arrays["root_pos"][i], arrays["root_quat"][i], arrays["q"][i],
                      mk or None, camera=camera, grasp_index=int(i))
