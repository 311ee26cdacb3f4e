"""The built-in hands, written from public kinematic numbers (see ``shared/REFERENCE.md``).

Both hands share one frame convention: the palm frame's origin is at the wrist end of the palm,
fingers extend along +z, the palm faces -y (fingers flex towards -y), and the thumb is on the +x
side (right hands). Collision geometry is capsules (finger links) and boxes (palm), which Newton
simulates cheaply.

* ``shadow``: 22 actuated finger joints (wrist fixed), 23 links.
* ``inspire``: 6 actuators (thumb yaw, thumb pitch, four finger flexions) driving 12 joints through
  mimic couplings, RH56-style.
"""

from __future__ import annotations

import numpy as np

from ..transforms import Pose, axis_angle_quat, mat_to_quat
from .annotate import DISTAL_PAD, capsule_contacts, capsule_spheres, face_grid, fingertip_pad
from .model import FINGERS, Geom, HandModel, Joint, Link, PointSet

_DENSITY = 1000.0  # kg/m^3, for link masses from capsule volumes


class HandBuilder:
    """Small helper to write a hand's tree, collision capsules and annotations."""

    def __init__(self, name: str, palm_half, palm_center):
        self.name = name
        self.links = [Link("palm", -1, None, mass=float(8 * np.prod(palm_half) * _DENSITY))]
        self.joints: list[Joint] = []
        self.actuated: list[str] = []
        self.geoms = [Geom(0, "box", Pose(palm_center), tuple(float(h) for h in palm_half))]
        self.fingers: list[str] = []
        self.tips: dict[str, PointSet] = {}
        self.contacts: list[PointSet] = []
        self.aux: list[PointSet] = []
        # points (radius 0) on the palmar face of the palm box, about 15 mm apart, edges included:
        # the palm's few keypoint spheres (added per hand) leave most of that face uncovered, and
        # a palm pressed a few millimetres into an object between them went unpenalised and unmeasured
        c, hx, hz = np.asarray(palm_center, np.float64), palm_half[0], palm_half[2]
        self.spheres: list[PointSet] = [face_grid(0, (c[0], c[1] - palm_half[1], c[2]), (hx, 0, 0), (0, 0, hz), (0, -1, 0),
                                                  int(np.ceil(2 * hx / 0.015)) + 1, int(np.ceil(2 * hz / 0.015)) + 1)]
        self.open: dict[str, float] = {}
        self.close: dict[str, float] = {}

    def index(self, name: str) -> int:
        return [l.name for l in self.links].index(name)

    def link(self, name, parent, joint=None, pos=(0, 0, 0), quat=(1, 0, 0, 0), axis=(1, 0, 0),
             limits=(0.0, 0.0), mimic=None, multiplier=1.0, offset=0.0, open_q=0.0, close=0.0):
        if joint is not None:
            self.joints.append(Joint(joint, "revolute", float(limits[0]), float(limits[1]), mimic, multiplier, offset))
            if mimic is None:
                self.actuated.append(joint)
                self.open[joint], self.close[joint] = open_q, close
        self.links.append(Link(name, self.index(parent), joint, Pose(pos, quat), np.asarray(axis, float)))
        return len(self.links) - 1

    def capsule(self, link: int, radius: float, length: float):
        """Capsule along local +z whose axis runs from 0 to ``length`` (caps extend by ``radius``)."""
        self.geoms.append(Geom(link, "capsule", Pose((0, 0, length / 2)), (radius, length / 2)))
        vol = np.pi * radius**2 * length + 4 / 3 * np.pi * radius**3
        self.links[link].mass = float(max(vol * _DENSITY, 0.005))
        self.spheres.append(capsule_spheres(link, radius, length))

    def finger(self, finger: str, middle, distal, tip_length: float, tip_radius: float, palmar=(0.0, -1.0, 0.0)):
        """Annotate a finger: ``middle``/``distal`` are (link, radius, axis length); ``palmar`` the side its
        pad faces in those links' frames (the side their flexion moves them)."""
        fi = len(self.fingers)
        self.fingers.append(finger)
        ml, mr, mlen = middle
        dl, dr, dlen = distal
        self.contacts.append(capsule_contacts(ml, mr, mlen, fi, "middle", palmar=palmar))
        self.contacts.append(capsule_contacts(dl, dr, dlen, fi, "distal", pad_angles=(30.0, 60.0), palmar=palmar, **DISTAL_PAD))
        self.tips[finger] = fingertip_pad(dl, tip_radius, tip_length - tip_radius, fi, palmar=palmar)

    def build(self, description: str) -> HandModel:
        order = [f for f in FINGERS if f in self.fingers]
        remap = {self.fingers.index(f): i for i, f in enumerate(order)}
        contacts = PointSet.concat(self.contacts)
        contacts.finger = np.array([remap[f] for f in contacts.finger], np.int32)
        tips = PointSet.concat([self.tips[f] for f in order])
        tips.finger = np.arange(len(order), dtype=np.int32)
        return HandModel(
            name=self.name,
            links=self.links,
            joints=self.joints,
            actuated=self.actuated,
            geoms=self.geoms,
            fingers=tuple(order),
            fingertips=tips,
            contacts=contacts,
            aux=PointSet.concat(self.aux),
            spheres=PointSet.concat(self.spheres),
            open_pose=np.array([self.open[n] for n in self.actuated]),
            close_direction=np.array([self.close[n] for n in self.actuated]),
            description=description,
        )


def shadow() -> HandModel:
    """Shadow Dexterous Hand, 22 finger DoF. Joint numbering as in REFERENCE.md (J0 distal)."""
    palm_half, palm_center = (0.045, 0.011, 0.048), (0.0, 0.0, 0.048)
    b = HandBuilder("shadow", palm_half, palm_center)
    lens, radii = (0.045, 0.025, 0.026), (0.010, 0.008, 0.007)
    flex = (0.0, 1.571)

    def chain(prefix: str, parent: str, knuckle_pos, finger: str, abd_limits=(-0.349, 0.349), abd_axis=(0, -1, 0)):
        kn = b.link(f"{prefix}knuckle", parent, f"{prefix.upper()}J3", knuckle_pos, axis=abd_axis, limits=abd_limits)
        pr = b.link(f"{prefix}proximal", f"{prefix}knuckle", f"{prefix.upper()}J2", axis=(1, 0, 0), limits=flex, close=1.0)
        md = b.link(f"{prefix}middle", f"{prefix}proximal", f"{prefix.upper()}J1", (0, 0, lens[0]), axis=(1, 0, 0), limits=flex, close=1.0)
        ds = b.link(f"{prefix}distal", f"{prefix}middle", f"{prefix.upper()}J0", (0, 0, lens[1]), axis=(1, 0, 0), limits=flex, close=1.0)
        del kn
        b.capsule(pr, radii[0], lens[0])
        b.capsule(md, radii[1], lens[1])
        b.capsule(ds, radii[2], lens[2] - radii[2])
        b.finger(finger, (md, radii[1], lens[1]), (ds, radii[2], lens[2] - radii[2]), lens[2], radii[2])
        b.aux.append(capsule_contacts(pr, radii[0], lens[0], -1, "middle", fractions=(0.5,), angles=(0.0,)))

    chain("ff", "palm", (0.033, 0.0, 0.095), "index")
    chain("mf", "palm", (0.011, 0.0, 0.099), "middle")
    chain("rf", "palm", (-0.011, 0.0, 0.095), "ring")
    b.link("lfmetacarpal", "palm", "LFJ4", (-0.017, 0.0, 0.044), axis=(0.573576, 0, 0.819152), limits=(0.0, 0.785))
    chain("lf", "lfmetacarpal", (-0.017, 0.0, 0.044), "little")

    # thumb: base on the palmar side, tilted 45 degrees about y
    q_base = axis_angle_quat([0, 1, 0], 0.785398)
    th_lens, th_r = (0.038, 0.032, 0.0275), (0.012, 0.010, 0.009)
    b.link("thbase", "palm", "THJ4", (0.034, -0.009, 0.029), q_base, axis=(0, 0, -1), limits=(-1.047, 1.047), open_q=0.6)
    # THJ3 closes the thumb across the palm (into opposition), sideways to its pad: the verifier's squeeze holds it
    # (HandModel.squeeze_joints)
    tp = b.link("thproximal", "thbase", "THJ3", axis=(1, 0, 0), limits=(0.0, 1.222), open_q=0.3, close=1.0)
    b.link("thhub", "thproximal", "THJ2", (0, 0, th_lens[0]), axis=(1, 0, 0), limits=(-0.209, 0.209))
    tm = b.link("thmiddle", "thhub", "THJ1", axis=(0, 1, 0), limits=(-0.524, 0.524), close=-0.5)
    td = b.link("thdistal", "thmiddle", "THJ0", (0, 0, th_lens[1]), axis=(0, 1, 0), limits=(-1.571, 0.0), close=-1.0)
    b.capsule(tp, th_r[0], th_lens[0])
    b.capsule(tm, th_r[1], th_lens[1])
    b.capsule(td, th_r[2], th_lens[2] - th_r[2])
    # its middle and distal joints turn about the links' y axis and flex them towards their -x: the pad faces -x
    b.finger("thumb", (tm, th_r[1], th_lens[1]), (td, th_r[2], th_lens[2] - th_r[2]), th_lens[2], th_r[2], palmar=(-1.0, 0.0, 0.0))
    b.aux.append(capsule_contacts(tp, th_r[0], th_lens[0], -1, "middle", fractions=(0.5,), angles=(0.0,)))
    # palm: auxiliary contacts on the palmar face, keypoint spheres inside the palm
    b.aux.append(face_grid(0, (0.0, -palm_half[1], 0.05), (0.03, 0, 0), (0, 0, 0.03), (0, -1, 0), 3, 3))
    b.spheres.append(face_grid(0, (0.0, 0.0, 0.05), (0.03, 0, 0), (0, 0, 0.03), (0, -1, 0), 3, 3, radius=palm_half[1]))
    return b.build("Shadow Dexterous Hand (22 finger DoF, wrist fixed), capsule/box collision model")


def inspire() -> HandModel:
    """Inspire RH56-style hand: 6 actuators driving 12 joints through mimic couplings."""
    palm_half, palm_center = (0.042, 0.012, 0.051), (0.0, 0.0, 0.051)
    b = HandBuilder("inspire", palm_half, palm_center)
    prox_len, prox_r, dist_r = 0.032, 0.0085, 0.0075
    fingers = (  # name, x, mcp z, tip length (PIP -> tip), distal upper limit
        ("index", 0.0285, 0.102, 0.046, 1.75),
        ("middle", 0.0095, 0.104, 0.049, 1.75),
        ("ring", -0.0095, 0.102, 0.046, 1.80),
        ("little", -0.0285, 0.099, 0.038, 1.87),
    )
    prox_upper = 1.62
    for name, x, z, tip, dist_upper in fingers:
        p = b.link(f"{name}_proximal", "palm", f"{name}_proximal_joint", (x, 0.0, z), axis=(1, 0, 0),
                   limits=(0.0, prox_upper), close=1.0)
        d = b.link(f"{name}_distal", f"{name}_proximal", f"{name}_distal_joint", (0, 0, prox_len), axis=(1, 0, 0),
                   limits=(0.0, dist_upper), mimic=f"{name}_proximal_joint", multiplier=dist_upper / prox_upper)
        b.capsule(p, prox_r, prox_len)
        b.capsule(d, dist_r, tip - dist_r)
        b.finger(name, (p, prox_r, prox_len), (d, dist_r, tip - dist_r), tip, dist_r)
    # thumb: yaw about -z swings it from beside the palm to in front of it; the pitch chain flexes
    # towards the local -y, which faces the fingers once the thumb is opposed. Base, elevation and
    # the turn of the thumb about its own axis are chosen so that the thumb and index pads can
    # oppose each other in a pinch (pad normals within ~20 degrees of anti-parallel at 2 cm).
    z_l = np.array([1.0, 0.0, 1.0]) / np.linalg.norm([1.0, 0.0, 1.0])  # 45 degrees up from the palm plane
    y_l = np.array([0.0, 1.0, 0.0])
    R_tb = np.stack([np.cross(y_l, z_l), y_l, z_l], axis=1)
    R_tb = _rot_about(z_l, -np.pi / 2) @ R_tb  # turn the pad to face the fingers once opposed
    th_len, th_r = (0.040, 0.028, 0.030), (0.0095, 0.0085, 0.008)
    b.link("thumb_base", "palm", "thumb_yaw_joint", (0.030, -0.012, 0.030), axis=(0, 0, -1), limits=(0.0, 1.30), open_q=1.0)
    tp = b.link("thumb_proximal", "thumb_base", "thumb_pitch_joint", (0.010, -0.004, 0.006), mat_to_quat(R_tb),
                axis=(1, 0, 0), limits=(0.0, 0.68), close=1.0)
    tm = b.link("thumb_middle", "thumb_proximal", "thumb_middle_joint", (0, 0, th_len[0]), axis=(1, 0, 0),
                limits=(0.0, 0.68), mimic="thumb_pitch_joint", multiplier=1.0)
    td = b.link("thumb_distal", "thumb_middle", "thumb_distal_joint", (0, 0, th_len[1]), axis=(1, 0, 0),
                limits=(0.0, 0.77), mimic="thumb_pitch_joint", multiplier=0.77 / 0.68)
    b.capsule(tp, th_r[0], th_len[0])
    b.capsule(tm, th_r[1], th_len[1])
    b.capsule(td, th_r[2], th_len[2] - th_r[2])
    b.finger("thumb", (tm, th_r[1], th_len[1]), (td, th_r[2], th_len[2] - th_r[2]), th_len[2], th_r[2])
    b.aux.append(capsule_contacts(tp, th_r[0], th_len[0], -1, "middle", fractions=(0.5,), angles=(0.0,)))
    b.aux.append(face_grid(0, (0.0, -palm_half[1], 0.055), (0.03, 0, 0), (0, 0, 0.035), (0, -1, 0), 3, 3))
    b.spheres.append(face_grid(0, (0.0, 0.0, 0.055), (0.03, 0, 0), (0, 0, 0.035), (0, -1, 0), 3, 3, radius=palm_half[1]))
    return b.build("Inspire RH56-style hand (6 actuators, 12 joints with mimic couplings), capsule/box collision model")


def _rot_about(axis, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


BUILTIN = {"shadow": shadow, "inspire": inspire}
