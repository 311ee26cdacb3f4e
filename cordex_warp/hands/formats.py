"""Hand file formats: URDF and MJCF export, URDF and MJCF import (plus an annotation file).

Export writes standard files that other tools load (pytorch-kinematics, Newton, MuJoCo):

* URDF has no capsule, so a capsule is written as a cylinder and two spheres; mimic joints use
  ``<mimic>``; a joint with a non-identity ``post`` transform gets an intermediate link.
* MJCF is written in radians (``<compiler angle="radian"/>``), capsules as ``fromto`` geoms,
  mimic couplings as ``<equality><joint polycoef=...>`` and one position actuator per DoF.

Import reads the kinematic tree and collision primitives; the annotations the later stages need
(fingers, fingertips, contact candidates, ...) come from an annotation file, see
:mod:`cordex_warp.hands.annotations`. MJCF goes through MuJoCo's own compiler, so defaults,
classes and degree/radian settings are resolved exactly as MuJoCo resolves them.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET

import numpy as np

from ..errors import CordexError
from ..npz_io import write_text_atomic  # noqa: F401  (re-exported: the hands' text formats are written with it)
from ..transforms import Pose, mat_to_rpy, rpy_to_mat
from .model import Geom, HandModel, Joint, Link


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


# ----------------------------------------------------------------------------------- URDF
def to_urdf(hand: HandModel) -> str:
    robot = ET.Element("robot", name=hand.name)
    by_link: dict[int, list[Geom]] = {}
    for g in hand.geoms:
        by_link.setdefault(g.link, []).append(g)

    def add_link(name: str, mass: float, geoms: list[Geom], inertia):
        el = ET.SubElement(robot, "link", name=name)
        inert = ET.SubElement(el, "inertial")
        ET.SubElement(inert, "origin", xyz="0 0 0", rpy="0 0 0")
        ET.SubElement(inert, "mass", value=f"{mass:.9g}")
        i = inertia
        ET.SubElement(inert, "inertia", ixx=f"{i[0]:.9g}", ixy="0", ixz="0", iyy=f"{i[1]:.9g}", iyz="0", izz=f"{i[2]:.9g}")
        for g in geoms:
            parts = []
            if g.kind == "capsule":
                r, hh = g.size
                parts.append((g.pose, ("cylinder", {"radius": r, "length": 2 * hh})))
                for s in (-1, 1):
                    parts.append((g.pose * Pose((0, 0, s * hh)), ("sphere", {"radius": r})))
            elif g.kind == "cylinder":
                r, hh = g.size
                parts.append((g.pose, ("cylinder", {"radius": r, "length": 2 * hh})))
            elif g.kind == "box":
                parts.append((g.pose, ("box", {"size": _fmt(2 * np.asarray(g.size))})))
            elif g.kind == "sphere":
                parts.append((g.pose, ("sphere", {"radius": g.size[0]})))
            for tag in ("collision", "visual"):
                for pose, (kind, attrs) in parts:
                    c = ET.SubElement(el, tag)
                    ET.SubElement(c, "origin", xyz=_fmt(pose.p), rpy=_fmt(mat_to_rpy(pose.R)))
                    geo = ET.SubElement(c, "geometry")
                    ET.SubElement(geo, kind, {k: (v if isinstance(v, str) else f"{v:.9g}") for k, v in attrs.items()})

    def add_joint(name, jtype, parent, child, origin: Pose, axis=None, joint: Joint | None = None):
        el = ET.SubElement(robot, "joint", name=name, type=jtype)
        ET.SubElement(el, "parent", link=parent)
        ET.SubElement(el, "child", link=child)
        ET.SubElement(el, "origin", xyz=_fmt(origin.p), rpy=_fmt(mat_to_rpy(origin.R)))
        if joint is not None:
            ET.SubElement(el, "axis", xyz=_fmt(axis))
            ET.SubElement(el, "limit", lower=f"{joint.lower:.9g}", upper=f"{joint.upper:.9g}",
                          effort=f"{joint.effort:.9g}", velocity=f"{joint.velocity:.9g}")
            if joint.mimic is not None:
                ET.SubElement(el, "mimic", joint=joint.mimic, multiplier=f"{joint.multiplier:.9g}", offset=f"{joint.offset:.9g}")

    jmap = {j.name: j for j in hand.joints}
    for i, l in enumerate(hand.links):
        add_link(l.name, l.mass, by_link.get(i, []), hand.link_inertia(i))
    for l in hand.links[1:]:
        parent = hand.links[l.parent].name
        if l.joint is None:
            add_joint(f"{l.name}_fixed", "fixed", parent, l.name, l.origin * l.post)
            continue
        j = jmap[l.joint]
        child = l.name
        if not l.post.is_identity():
            child = f"{l.name}__joint_frame"
            add_link(child, 1e-6, [], np.full(3, 1e-12))
            add_joint(f"{l.name}__post", "fixed", child, l.name, l.post)
        add_joint(j.name, j.type, parent, child, l.origin, l.axis, j)
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def from_urdf(path: str, annotations: dict) -> HandModel:
    from .annotations import apply_annotations

    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise CordexError(path, f"cannot read URDF: {e}") from None
    if root.tag != "robot":
        raise CordexError(path, "not a URDF file (no <robot> element)")
    link_el = {el.get("name"): el for el in root.findall("link")}
    joints = root.findall("joint")
    child_of = {}
    for j in joints:
        p, c = j.find("parent"), j.find("child")
        if p is None or c is None:
            raise CordexError(f"{path} joint '{j.get('name')}'", "needs <parent> and <child>")
        child_of[c.get("link")] = j
    roots = [n for n in link_el if n not in child_of]
    if len(roots) != 1:
        raise CordexError(path, f"expected one root link, found {roots}")
    children: dict[str, list] = {}
    for j in joints:
        children.setdefault(j.find("parent").get("link"), []).append(j)

    def origin_of(el) -> Pose:
        o = el.find("origin") if el is not None else None
        if o is None:
            return Pose()
        xyz = np.array([float(x) for x in o.get("xyz", "0 0 0").split()])
        rpy = np.array([float(x) for x in o.get("rpy", "0 0 0").split()])
        return Pose.from_matrix(np.block([[rpy_to_mat(rpy), xyz[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))

    links: list[Link] = []
    hj: list[Joint] = []
    geoms: list[Geom] = []
    order = [(roots[0], -1, None)]
    while order:
        name, parent, jel = order.pop(0)
        idx = len(links)
        el = link_el[name]
        mass_el = el.find("inertial/mass")
        mass = float(mass_el.get("value")) if mass_el is not None else 0.01
        if jel is None:
            links.append(Link(name, parent, None, mass=mass))
        else:
            jtype = jel.get("type")
            jname = jel.get("name")
            origin = origin_of(jel)
            ax_el = jel.find("axis")
            axis = np.array([float(x) for x in ax_el.get("xyz").split()]) if ax_el is not None else np.array([1.0, 0, 0])
            if jtype == "fixed":
                links.append(Link(name, parent, None, origin, mass=mass))
            elif jtype in ("revolute", "continuous", "prismatic"):
                lim = jel.find("limit")
                if jtype == "continuous":
                    lo, hi = -np.pi, np.pi
                elif lim is None:
                    raise CordexError(f"{path} joint '{jname}'", "needs <limit lower upper>")
                else:
                    lo, hi = float(lim.get("lower", 0)), float(lim.get("upper", 0))
                mim = jel.find("mimic")
                hj.append(Joint(jname, "prismatic" if jtype == "prismatic" else "revolute", lo, hi,
                                mim.get("joint") if mim is not None else None,
                                float(mim.get("multiplier", 1)) if mim is not None else 1.0,
                                float(mim.get("offset", 0)) if mim is not None else 0.0))
                links.append(Link(name, parent, jname, origin, axis, mass=mass))
            else:
                raise CordexError(f"{path} joint '{jname}'", f"unsupported joint type '{jtype}'")
        for c in el.findall("collision"):
            g = c.find("geometry")
            pose = origin_of(c)
            if g is None or len(g) == 0:
                continue
            kind = g[0]
            if kind.tag == "box":
                size = np.array([float(x) for x in kind.get("size").split()]) / 2
                geoms.append(Geom(idx, "box", pose, tuple(size)))
            elif kind.tag == "sphere":
                geoms.append(Geom(idx, "sphere", pose, (float(kind.get("radius")),)))
            elif kind.tag == "cylinder":
                geoms.append(Geom(idx, "cylinder", pose, (float(kind.get("radius")), float(kind.get("length")) / 2)))
            elif kind.tag == "capsule":  # a common extension
                geoms.append(Geom(idx, "capsule", pose, (float(kind.get("radius")), float(kind.get("length")) / 2)))
        for jc in children.get(name, []):
            order.append((jc.find("child").get("link"), idx, jc))
    return apply_annotations(os.path.splitext(os.path.basename(path))[0], links, hj, geoms, annotations,
                             source=os.path.abspath(path))


# ----------------------------------------------------------------------------------- MJCF
def to_mjcf(hand: HandModel, kp: float = 5.0) -> str:
    mj = ET.Element("mujoco", model=hand.name)
    ET.SubElement(mj, "compiler", angle="radian", autolimits="true")
    world = ET.SubElement(mj, "worldbody")
    by_link: dict[int, list[Geom]] = {}
    for g in hand.geoms:
        by_link.setdefault(g.link, []).append(g)
    jmap = {j.name: j for j in hand.joints}
    elems = {}
    for i, l in enumerate(hand.links):
        if l.parent < 0:
            body_pose, jpos, axis = Pose(), None, None
            parent_el = world
        else:
            body_pose = l.origin * l.post
            parent_el = elems[l.parent]
            jpos = l.post.inverse().p
            axis = l.post.R.T @ l.axis
        b = ET.SubElement(parent_el, "body", name=l.name, pos=_fmt(body_pose.p), quat=_fmt(body_pose.q))
        elems[i] = b
        ET.SubElement(b, "inertial", pos="0 0 0", mass=f"{max(l.mass, 1e-6):.9g}",
                      diaginertia=_fmt(np.maximum(hand.link_inertia(i), 1e-12)))
        if l.joint is not None:
            j = jmap[l.joint]
            ET.SubElement(b, "joint", name=j.name, type="hinge" if j.type == "revolute" else "slide",
                          pos=_fmt(jpos), axis=_fmt(axis), range=_fmt([j.lower, j.upper]))
        for k, g in enumerate(by_link.get(i, [])):
            name = f"{l.name}_geom{k}"
            if g.kind in ("capsule", "cylinder"):
                r, hh = g.size
                a, c = g.pose.apply([0, 0, -hh]), g.pose.apply([0, 0, hh])
                ET.SubElement(b, "geom", name=name, type=g.kind, size=f"{r:.9g}", fromto=_fmt(np.concatenate([a, c])))
            elif g.kind == "box":
                ET.SubElement(b, "geom", name=name, type="box", size=_fmt(g.size), pos=_fmt(g.pose.p), quat=_fmt(g.pose.q))
            else:
                ET.SubElement(b, "geom", name=name, type="sphere", size=_fmt(g.size[:1]), pos=_fmt(g.pose.p))
    mimics = [j for j in hand.joints if j.mimic is not None]
    if mimics:
        eq = ET.SubElement(mj, "equality")
        for j in mimics:
            ET.SubElement(eq, "joint", joint1=j.name, joint2=j.mimic, polycoef=_fmt([j.offset, j.multiplier, 0, 0, 0]))
    act = ET.SubElement(mj, "actuator")
    for n in hand.actuated:
        j = jmap[n]
        ET.SubElement(act, "position", name=f"{n}_act", joint=n, kp=f"{kp:.9g}", ctrlrange=_fmt([j.lower, j.upper]))
    ET.indent(mj)
    return ET.tostring(mj, encoding="unicode") + "\n"


def from_mjcf(path: str, annotations: dict) -> HandModel:
    import mujoco

    from .annotations import apply_annotations

    try:
        m = mujoco.MjModel.from_xml_path(path)
    except Exception as e:  # mujoco raises ValueError with its compiler's message
        raise CordexError(path, f"MuJoCo cannot compile this MJCF: {e}") from None

    def name(kind, i):
        return mujoco.mj_id2name(m, kind, i) or f"{'body' if kind == mujoco.mjtObj.mjOBJ_BODY else 'joint'}{i}"

    roots = [b for b in range(1, m.nbody) if m.body_parentid[b] == 0]
    if not roots:
        raise CordexError(path, "no body under <worldbody>")
    root = roots[0]
    links: list[Link] = []
    joints: list[Joint] = []
    geoms: list[Geom] = []
    body_link: dict[int, int] = {}
    jnames = {}
    for b in range(m.nbody):
        if b == 0 or not _descends(m, b, root):
            continue
        bpose = Pose(m.body_pos[b], m.body_quat[b])
        jids = [j for j in range(m.njnt) if m.jnt_bodyid[j] == b]
        if b == root:
            if any(int(m.jnt_type[j]) != int(mujoco.mjtJoint.mjJNT_FREE) for j in jids):
                raise CordexError(path, "the root body may only have a free joint (it is ignored)")
            links.append(Link(name(mujoco.mjtObj.mjOBJ_BODY, b), -1, None, mass=float(m.body_mass[b])))
            body_link[b] = 0
        else:
            parent = body_link[m.body_parentid[b]]
            bname = name(mujoco.mjtObj.mjOBJ_BODY, b)
            if not jids:
                links.append(Link(bname, parent, None, bpose, mass=float(m.body_mass[b])))
            for k, j in enumerate(jids):
                jt = int(m.jnt_type[j])
                if jt not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                    raise CordexError(f"{path} joint '{name(mujoco.mjtObj.mjOBJ_JOINT, j)}'", "only hinge and slide joints are supported")
                jn = name(mujoco.mjtObj.mjOBJ_JOINT, j)
                jnames[j] = jn
                lo, hi = (m.jnt_range[j] if m.jnt_limited[j] else (-np.pi, np.pi))
                joints.append(Joint(jn, "revolute" if jt == int(mujoco.mjtJoint.mjJNT_HINGE) else "prismatic", float(lo), float(hi)))
                jpos = np.array(m.jnt_pos[j], dtype=np.float64)
                origin = (bpose if k == 0 else Pose()) * Pose(jpos)
                last = k == len(jids) - 1
                lname = bname if last else f"{bname}__j{k}"
                links.append(Link(lname, parent, jn, origin, np.array(m.jnt_axis[j]), Pose(-jpos),
                                  mass=float(m.body_mass[b]) if last else 1e-6))
                parent = len(links) - 1
            body_link[b] = len(links) - 1
        for g in range(m.ngeom):
            if m.geom_bodyid[g] != b or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
                continue
            gt, size = int(m.geom_type[g]), m.geom_size[g]
            pose = Pose(m.geom_pos[g], m.geom_quat[g])
            li = body_link[b]
            if gt == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
                geoms.append(Geom(li, "capsule", pose, (float(size[0]), float(size[1]))))
            elif gt == int(mujoco.mjtGeom.mjGEOM_CYLINDER):
                geoms.append(Geom(li, "cylinder", pose, (float(size[0]), float(size[1]))))
            elif gt == int(mujoco.mjtGeom.mjGEOM_SPHERE):
                geoms.append(Geom(li, "sphere", pose, (float(size[0]),)))
            elif gt == int(mujoco.mjtGeom.mjGEOM_BOX):
                geoms.append(Geom(li, "box", pose, tuple(float(s) for s in size)))
            elif gt in (int(mujoco.mjtGeom.mjGEOM_MESH), int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)):
                # approximated by the geom's bounding box (documented limitation)
                c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
                geoms.append(Geom(li, "box", pose * Pose(c), tuple(float(s) for s in h)))
    for e in range(m.neq):
        if int(m.eq_type[e]) == int(mujoco.mjtEq.mjEQ_JOINT) and m.eq_obj1id[e] in jnames and m.eq_obj2id[e] in jnames:
            c = m.eq_data[e][:5]
            if np.any(np.abs(c[2:]) > 1e-12):
                raise CordexError(f"{path} equality {e}", "only linear joint couplings are supported")
            f = [j for j in joints if j.name == jnames[m.eq_obj1id[e]]][0]
            f.mimic, f.offset, f.multiplier = jnames[m.eq_obj2id[e]], float(c[0]), float(c[1])
    return apply_annotations(os.path.splitext(os.path.basename(path))[0], links, joints, geoms, annotations,
                             source=os.path.abspath(path))


def _descends(m, b: int, root: int) -> bool:
    while b > 0:
        if b == root:
            return True
        b = m.body_parentid[b]
    return False
