"""A hand as a USD articulation (schema in docs/usd_schema.md).

Layout::

    /<hand>                  Xform, PhysicsArticulationRootAPI, cordex:* annotations
      /<hand>/<link>         Xform at its pose for q = 0, PhysicsRigidBodyAPI + MassAPI
        /collision_<k>       Capsule | Cube | Sphere | Cylinder with PhysicsCollisionAPI
      /<hand>/joints/<name>  PhysicsRevoluteJoint / PrismaticJoint (axis X) / FixedJoint,
                             limits (degrees), angular drive, NewtonMimicAPI for couplings

Joint frames: the cordex joint ``origin * Rot(axis, q) * post`` is written with the joint axis
mapped to X: ``localRot0/localPos0 = origin * A``, ``localRot1/localPos1 = post^-1 * A`` with A
the smallest rotation taking X to ``axis``. ``cordex:axis`` keeps the axis so that the reader
recovers the original frames exactly; without it (a USD authored elsewhere) the axis is X.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import CordexError
from ..hands.model import FINGERS, SEGMENTS, Geom, HandModel, Joint, Link, PointSet
from ..transforms import Pose, rotation_between
from .usd_io import SCHEMA_VERSION, _pxr, author_inertia, default_prim, get_array, get_attr, new_stage, open_stage, save_stage, set_attr
from .usd_io import prim_name as _prim_name

_KINDS = {"fingertip": "fingertips", "contact": "contacts", "aux": "aux", "sphere": "spheres"}
DRIVE_KP = 5.0  # N m / rad, default joint drive (verification overrides it)
DRIVE_KD = 0.2


def _gf_pose(Gf, pose: Pose):
    w, x, y, z = pose.q
    return Gf.Vec3f(*pose.p.tolist()), Gf.Quatf(float(w), float(x), float(y), float(z))


def write_hand_usd(hand: HandModel, path: str, color=(0.75, 0.75, 0.78)):
    Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt = _pxr()
    stage = new_stage()
    root_path = Sdf.Path(f"/{_prim_name(hand.name)}")
    root = UsdGeom.Xform.Define(stage, root_path).GetPrim()
    stage.SetDefaultPrim(root)
    UsdPhysics.ArticulationRootAPI.Apply(root)
    # link poses at q = 0 with the root at the identity
    R, P = hand.fk_numpy(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, hand.dof)))
    link_prims = []
    for i, l in enumerate(hand.links):
        prim_path = root_path.AppendChild(_prim_name(l.name))
        x = UsdGeom.Xform.Define(stage, prim_path)
        pose = Pose.from_matrix(np.block([[R[0, i], P[0, i][:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
        p, q = _gf_pose(Gf, pose)
        x.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*pose.p.tolist()))
        x.AddOrientOp().Set(q)
        prim = x.GetPrim()
        UsdPhysics.RigidBodyAPI.Apply(prim)
        mass = UsdPhysics.MassAPI.Apply(prim)
        mass.CreateMassAttr(float(l.mass))
        mass.CreateCenterOfMassAttr(Gf.Vec3f(0.0, 0.0, 0.0))
        # link_inertia is a diagonal about the link origin (the centre of mass above): identity axes
        author_inertia(mass, hand.link_inertia(i))
        set_attr(prim, "cordex:linkName", "String", l.name)
        link_prims.append(prim_path)
    for k, g in enumerate(hand.geoms):
        gpath = link_prims[g.link].AppendChild(f"collision_{k}")
        if g.kind == "capsule":
            shape = UsdGeom.Capsule.Define(stage, gpath)
            shape.CreateAxisAttr("Z")
            shape.CreateRadiusAttr(float(g.size[0]))
            shape.CreateHeightAttr(float(2 * g.size[1]))
        elif g.kind == "cylinder":
            shape = UsdGeom.Cylinder.Define(stage, gpath)
            shape.CreateAxisAttr("Z")
            shape.CreateRadiusAttr(float(g.size[0]))
            shape.CreateHeightAttr(float(2 * g.size[1]))
        elif g.kind == "sphere":
            shape = UsdGeom.Sphere.Define(stage, gpath)
            shape.CreateRadiusAttr(float(g.size[0]))
        elif g.kind == "box":
            shape = UsdGeom.Cube.Define(stage, gpath)
            shape.CreateSizeAttr(1.0)
        else:
            raise CordexError(f"hand '{hand.name}' geom {k}", f"unknown kind '{g.kind}'")
        shape.AddTranslateOp().Set(Gf.Vec3d(*g.pose.p.tolist()))
        shape.AddOrientOp().Set(_gf_pose(Gf, g.pose)[1])
        if g.kind == "box":
            shape.AddScaleOp().Set(Gf.Vec3f(*(2 * np.asarray(g.size)).tolist()))
        shape.CreateDisplayColorAttr([Gf.Vec3f(*color)])
        UsdPhysics.CollisionAPI.Apply(shape.GetPrim())
    jscope = root_path.AppendChild("joints")
    UsdGeom.Scope.Define(stage, jscope)
    jmap = {j.name: j for j in hand.joints}
    joint_paths = {}
    for i, l in enumerate(hand.links[1:], start=1):
        b0, b1 = link_prims[l.parent], link_prims[i]
        if l.joint is None:
            jp = jscope.AppendChild(_prim_name(f"{l.name}_fixed"))
            joint = UsdPhysics.FixedJoint.Define(stage, jp)
            j0, j1 = l.origin * l.post, Pose()
        else:
            j = jmap[l.joint]
            jp = jscope.AppendChild(_prim_name(j.name))
            A = Pose(q=rotation_between([1.0, 0, 0], l.axis))
            j0, j1 = l.origin * A, l.post.inverse() * A
            if j.type == "revolute":
                joint = UsdPhysics.RevoluteJoint.Define(stage, jp)
                joint.CreateLowerLimitAttr(math.degrees(j.lower))
                joint.CreateUpperLimitAttr(math.degrees(j.upper))
                drive = UsdPhysics.DriveAPI.Apply(joint.GetPrim(), "angular")
                drive.CreateStiffnessAttr(DRIVE_KP * math.pi / 180.0)  # USD angular gains are per degree
                drive.CreateDampingAttr(DRIVE_KD * math.pi / 180.0)
            else:
                joint = UsdPhysics.PrismaticJoint.Define(stage, jp)
                joint.CreateLowerLimitAttr(float(j.lower))
                joint.CreateUpperLimitAttr(float(j.upper))
                drive = UsdPhysics.DriveAPI.Apply(joint.GetPrim(), "linear")
                drive.CreateStiffnessAttr(DRIVE_KP)
                drive.CreateDampingAttr(DRIVE_KD)
            drive.CreateTypeAttr("force")
            joint.CreateAxisAttr("X")
            set_attr(joint.GetPrim(), "cordex:axis", "Double3", Gf.Vec3d(*l.axis.tolist()))
            set_attr(joint.GetPrim(), "cordex:effort", "Double", float(j.effort))
            set_attr(joint.GetPrim(), "cordex:velocity", "Double", float(j.velocity))
            set_attr(joint.GetPrim(), "cordex:jointName", "String", j.name)
            joint_paths[j.name] = jp
        joint.CreateBody0Rel().SetTargets([b0])
        joint.CreateBody1Rel().SetTargets([b1])
        p0, q0 = _gf_pose(Gf, j0)
        p1, q1 = _gf_pose(Gf, j1)
        joint.CreateLocalPos0Attr(p0)
        joint.CreateLocalRot0Attr(q0)
        joint.CreateLocalPos1Attr(p1)
        joint.CreateLocalRot1Attr(q1)
    for j in hand.joints:
        if j.mimic is None:
            continue
        prim = stage.GetPrimAtPath(joint_paths[j.name])
        prim.AddAppliedSchema("NewtonMimicAPI")
        prim.CreateRelationship("newton:mimicJoint").SetTargets([joint_paths[j.mimic]])
        off = math.degrees(j.offset) if j.type == "revolute" else j.offset
        prim.CreateAttribute("newton:mimicCoef0", Sdf.ValueTypeNames.Float).Set(float(off))
        prim.CreateAttribute("newton:mimicCoef1", Sdf.ValueTypeNames.Float).Set(float(j.multiplier))
    # annotations on the root
    set_attr(root, "cordex:kind", "String", "hand")
    set_attr(root, "cordex:schemaVersion", "Int", SCHEMA_VERSION)
    set_attr(root, "cordex:name", "String", hand.name)
    set_attr(root, "cordex:description", "String", hand.description)
    set_attr(root, "cordex:fingers", "TokenArray", list(hand.fingers))
    set_attr(root, "cordex:actuated", "TokenArray", list(hand.actuated))
    set_attr(root, "cordex:openPose", "DoubleArray", hand.open_pose)
    set_attr(root, "cordex:closeDirection", "DoubleArray", hand.close_direction)
    for kind, field in _KINDS.items():
        ps: PointSet = getattr(hand, field)
        set_attr(root, f"cordex:{kind}:link", "TokenArray", [hand.links[i].name for i in ps.link])
        set_attr(root, f"cordex:{kind}:position", "Double3Array", ps.pos.astype(np.float64))
        set_attr(root, f"cordex:{kind}:normal", "Double3Array", ps.normal.astype(np.float64))
        set_attr(root, f"cordex:{kind}:finger", "IntArray", ps.finger.astype(np.int32))
        set_attr(root, f"cordex:{kind}:segment", "IntArray", ps.segment.astype(np.int32))
        set_attr(root, f"cordex:{kind}:radius", "DoubleArray", ps.radius.astype(np.float64))
    set_attr(root, "cordex:segments", "TokenArray", list(SEGMENTS))
    save_stage(stage, path)


def _pose_of(pos, rot) -> Pose:
    return Pose(np.array(pos, dtype=np.float64), [rot.GetReal(), *rot.GetImaginary()])


def _annotation_column(root, kind: str, attr: str, n: int, where: str, dtype=np.float64, width=None) -> np.ndarray:
    """``cordex:<kind>:<attr>``: one value (``width`` values) per point of the set, refused otherwise."""
    a = get_array(root, f"cordex:{kind}:{attr}", dtype, where=where)
    want = (n,) if width is None else (n, width)
    if a.size == 0 and n == 0:
        return a.reshape(want)
    if a.shape != want:
        raise CordexError(where, f"annotation 'cordex:{kind}:{attr}' has {len(a)} values, but 'cordex:{kind}:link' "
                                 f"has {n}: each point needs one of each")
    return a


def read_hand_usd(path: str) -> HandModel:
    _, _, Usd, UsdGeom, UsdPhysics, _ = _pxr()
    stage = open_stage(path)
    root = default_prim(stage, path, "hand")
    where = f"{path}:{root.GetPath()}"
    bodies = [p for p in root.GetChildren() if p.HasAPI(UsdPhysics.RigidBodyAPI)]
    if not bodies:
        raise CordexError(where, "hand has no rigid-body links")
    body_name = {p.GetPath(): (get_attr(p, "cordex:linkName") or p.GetName()) for p in bodies}
    joints_scope = root.GetChild("joints")
    joint_prims = [p for p in (joints_scope.GetChildren() if joints_scope else []) if p.IsA(UsdPhysics.Joint)]
    parent_of: dict = {}
    for jp in joint_prims:
        j = UsdPhysics.Joint(jp)
        t0, t1 = j.GetBody0Rel().GetTargets(), j.GetBody1Rel().GetTargets()
        if len(t0) != 1 or len(t1) != 1 or t0[0] not in body_name or t1[0] not in body_name:
            raise CordexError(f"{path}:{jp.GetPath()}", "joint must connect two links of this hand")
        if t1[0] in parent_of:
            raise CordexError(f"{path}:{jp.GetPath()}", f"link {t1[0]} has two parent joints")
        parent_of[t1[0]] = (t0[0], jp)
    roots = [b.GetPath() for b in bodies if b.GetPath() not in parent_of]
    if len(roots) != 1:
        raise CordexError(where, f"expected one root link, found {len(roots)}")
    order, index = [roots[0]], {roots[0]: 0}
    links = [Link(body_name[roots[0]], -1, None)]
    joints: list[Joint] = []
    mimic_rel = {}
    k = 0
    while k < len(order):
        cur = order[k]
        for child, (par, jp) in sorted(parent_of.items(), key=lambda kv: str(kv[0])):
            if par != cur:
                continue
            j = UsdPhysics.Joint(jp)
            j0 = _pose_of(j.GetLocalPos0Attr().Get(), j.GetLocalRot0Attr().Get())
            j1 = _pose_of(j.GetLocalPos1Attr().Get(), j.GetLocalRot1Attr().Get())
            name = body_name[child]
            if jp.IsA(UsdPhysics.FixedJoint):
                links.append(Link(name, index[cur], None, j0 * j1.inverse()))
            elif jp.IsA(UsdPhysics.RevoluteJoint) or jp.IsA(UsdPhysics.PrismaticJoint):
                rev = jp.IsA(UsdPhysics.RevoluteJoint)
                typed = UsdPhysics.RevoluteJoint(jp) if rev else UsdPhysics.PrismaticJoint(jp)
                usd_axis = {"X": [1.0, 0, 0], "Y": [0, 1.0, 0], "Z": [0, 0, 1.0]}[typed.GetAxisAttr().Get()]
                axis = get_attr(jp, "cordex:axis")
                axis = np.array(axis if axis is not None else usd_axis, dtype=np.float64)
                # cordex wrote the X axis through A; another tool's Y/Z axis is kept in the joint frame
                A = Pose(q=rotation_between(usd_axis, axis)) if get_attr(jp, "cordex:axis") is not None else Pose()
                origin = j0 * A.inverse()
                post = A * j1.inverse()
                lo, hi = typed.GetLowerLimitAttr().Get(), typed.GetUpperLimitAttr().Get()
                if lo is None or hi is None:
                    raise CordexError(f"{path}:{jp.GetPath()}", "joint needs lower and upper limits")
                scale = math.pi / 180.0 if rev else 1.0
                jname = get_attr(jp, "cordex:jointName") or jp.GetName()
                joints.append(Joint(jname, "revolute" if rev else "prismatic", lo * scale, hi * scale,
                                    effort=float(get_attr(jp, "cordex:effort", 10.0)),
                                    velocity=float(get_attr(jp, "cordex:velocity", 3.0))))
                if "NewtonMimicAPI" in jp.GetAppliedSchemas():
                    tgt = jp.GetRelationship("newton:mimicJoint").GetTargets()
                    if not tgt:
                        raise CordexError(f"{path}:{jp.GetPath()}", "NewtonMimicAPI without newton:mimicJoint")
                    c0 = float(get_attr(jp, "newton:mimicCoef0", 0.0)) * scale
                    c1 = float(get_attr(jp, "newton:mimicCoef1", 1.0))
                    mimic_rel[jname] = (tgt[0], c0, c1)
                links.append(Link(name, index[cur], jname, origin, usd_axis if axis is None else axis, post))
            else:
                raise CordexError(f"{path}:{jp.GetPath()}", f"unsupported joint type {jp.GetTypeName()}")
            index[child] = len(links) - 1
            order.append(child)
            mass_attr = UsdPhysics.MassAPI(stage.GetPrimAtPath(child)).GetMassAttr()
            if mass_attr and mass_attr.HasAuthoredValue():
                links[-1].mass = float(mass_attr.Get())
        k += 1
    if len(order) != len(bodies):
        raise CordexError(where, "some links are not connected to the root")
    jname_by_path = {jp.GetPath(): (get_attr(jp, "cordex:jointName") or jp.GetName()) for jp in joint_prims}
    for j in joints:
        if j.name in mimic_rel:
            tgt, c0, c1 = mimic_rel[j.name]
            if tgt not in jname_by_path:
                raise CordexError(f"{path} joint '{j.name}'", f"mimic leader {tgt} is not a joint of this hand")
            j.mimic, j.offset, j.multiplier = jname_by_path[tgt], c0, c1
    geoms = []
    for bpath in order:
        li = index[bpath]
        for g in stage.GetPrimAtPath(bpath).GetChildren():
            if not g.HasAPI(UsdPhysics.CollisionAPI):
                continue
            xf = UsdGeom.Xformable(g).GetLocalTransformation()
            m = np.array(xf, dtype=np.float64).T  # Gf matrices are row-vector convention
            scale = np.linalg.norm(m[:3, :3], axis=0)
            rot = m[:3, :3] / scale
            pose = Pose.from_matrix(np.block([[rot, m[:3, 3:4]], [np.zeros((1, 3)), np.ones((1, 1))]]))
            if g.IsA(UsdGeom.Capsule) or g.IsA(UsdGeom.Cylinder):
                s = UsdGeom.Capsule(g) if g.IsA(UsdGeom.Capsule) else UsdGeom.Cylinder(g)
                if s.GetAxisAttr().Get() != "Z":
                    raise CordexError(f"{path}:{g.GetPath()}", "only Z-axis capsules/cylinders are supported")
                kind = "capsule" if g.IsA(UsdGeom.Capsule) else "cylinder"
                geoms.append(Geom(li, kind, pose, (float(s.GetRadiusAttr().Get()), float(s.GetHeightAttr().Get()) / 2)))
            elif g.IsA(UsdGeom.Sphere):
                geoms.append(Geom(li, "sphere", pose, (float(UsdGeom.Sphere(g).GetRadiusAttr().Get()),)))
            elif g.IsA(UsdGeom.Cube):
                size = float(UsdGeom.Cube(g).GetSizeAttr().Get())
                geoms.append(Geom(li, "box", pose, tuple((scale * size / 2).tolist())))
    link_idx = {l.name: i for i, l in enumerate(links)}
    fingers = tuple(get_attr(root, "cordex:fingers") or [])
    unknown = [f for f in fingers if f not in FINGERS]
    if unknown:
        raise CordexError(where, f"annotation 'cordex:fingers' names unknown fingers {unknown[:3]}; use {', '.join(FINGERS)}")
    if len(set(fingers)) != len(fingers):
        raise CordexError(where, "annotation 'cordex:fingers' names a finger twice")
    sets = {}
    for kind, field in _KINDS.items():
        names = get_attr(root, f"cordex:{kind}:link")
        if names is None:
            raise CordexError(where, f"missing annotation 'cordex:{kind}:link'")
        missing = [n for n in names if n not in link_idx]
        if missing:
            raise CordexError(where, f"annotation 'cordex:{kind}' names unknown links {missing[:3]}")
        n = len(names)
        finger = _annotation_column(root, kind, "finger", n, where, np.int32)
        segment = _annotation_column(root, kind, "segment", n, where, np.int32)
        if n and (finger.min() < -1 or finger.max() >= len(fingers)):
            raise CordexError(where, f"annotation 'cordex:{kind}:finger' holds {int(finger.min() if finger.min() < -1 else finger.max())}, "
                                     f"not a finger index (0 to {len(fingers) - 1}, -1 for none)")
        if n and (segment.min() < -1 or segment.max() >= len(SEGMENTS)):
            raise CordexError(where, f"annotation 'cordex:{kind}:segment' holds {int(segment.min() if segment.min() < -1 else segment.max())}, "
                                     f"not a segment index (0 to {len(SEGMENTS) - 1}, -1 for none)")
        sets[field] = PointSet(np.array([link_idx[x] for x in names], np.int32),
                               _annotation_column(root, kind, "position", n, where, width=3),
                               _annotation_column(root, kind, "normal", n, where, width=3), finger, segment,
                               _annotation_column(root, kind, "radius", n, where))
    return HandModel(
        name=str(get_attr(root, "cordex:name", root.GetName())),
        links=links, joints=joints, actuated=list(get_attr(root, "cordex:actuated") or []), geoms=geoms,
        fingers=fingers, open_pose=get_array(root, "cordex:openPose", where=where),
        close_direction=get_array(root, "cordex:closeDirection", where=where),
        description=str(get_attr(root, "cordex:description", "")), source=str(path), **sets,
    )
