"""The annotation file that turns any MJCF/URDF hand into a cordex hand.

A JSON file (``"format": "cordex-hand-annotations", "version": 1``); every field but ``fingers``
is optional::

    {
      "format": "cordex-hand-annotations", "version": 1,
      "name": "my_hand",
      "palmar": [0, -1, 0],              # palm-facing direction in the finger link frames
      "fingers": {                       # finger name -> its middle and distal links and tip
        "thumb": {"middle": "th_mid", "distal": "th_dist", "tip": [0, 0, 0.03], "radius": 0.009,
                  "palmar": [-1, 0, 0]},  # this finger's pad side, where its links' flexion moves them
        "index": {"middle": "if_mid", "distal": "if_dist", "tip": [0, 0, 0.028]}
      },
      "actuated": ["th_j0", ...],        # default: every joint that is not a mimic joint
      "contacts": "auto",                # or a list of {"link", "position", "normal", "finger", "segment"}
      "aux": [{"link": "palm", "position": [0, -0.01, 0.05], "normal": [0, -1, 0]}],
      "spheres": "auto",                 # or a list of {"link", "position", "radius"}
      "open_pose": {"th_j0": 0.3},       # default 0 (clipped to the limits)
      "close_direction": {"if_j1": 1.0}  # default: towards the larger side of each joint's range
    }

Finger names are ``thumb, index, middle, ring, little`` (any subset). ``tip`` is the fingertip
pad in the distal link's frame. With ``"contacts": "auto"`` candidates are laid on the palmar
side of each middle link (from its origin to the distal link's origin) and distal link (from
its origin to the tip), at the radius of the link's collision shape (or ``radius``, default 8 mm).
The verifier squeezes only the closing joints that press those pads (``HandModel.squeeze_joints``):
a wrong ``palmar`` leaves that finger's joints held, which ``cordex hands show`` reports.
"""

from __future__ import annotations

import numpy as np

from ..errors import CordexError, read_versioned_json
from ..transforms import Pose
from .annotate import DISTAL_PAD, capsule_contacts, capsule_spheres
from .model import FINGERS, SEGMENTS, Geom, HandModel, Joint, Link, PointSet

FORMAT = "cordex-hand-annotations"
VERSION = 1


def load_annotations(path: str) -> dict:
    ann = read_versioned_json(path, FORMAT, VERSION, "cordex hand annotation file")
    if not isinstance(ann.get("fingers"), dict) or not ann["fingers"]:
        raise CordexError(path, "annotation file needs a non-empty \"fingers\" table")
    ann["_path"] = path
    return ann


def _rest_poses(links: list[Link]) -> list[Pose]:
    out = []
    for l in links:
        local = l.origin * l.post
        out.append(local if l.parent < 0 else out[l.parent] * local)
    return out


def _link_radius(li: int, geoms: list[Geom], default: float) -> float:
    for g in geoms:
        if g.link == li:
            return float(g.size[0]) if g.kind in ("capsule", "cylinder", "sphere") else float(min(g.size))
    return default


def _segment_points(ps: PointSet, start, end, palmar) -> PointSet:
    """Map points made for a +z capsule (palmar -y) onto the segment start->end of a link."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    z = end - start
    z = z / np.linalg.norm(z)
    p = np.asarray(palmar, float)
    p = p - np.dot(p, z) * z
    if np.linalg.norm(p) < 1e-9:
        raise CordexError("annotation 'palmar'", "palmar direction is parallel to a finger segment")
    y = -p / np.linalg.norm(p)
    R = np.stack([np.cross(y, z), y, z], axis=1)
    ps.pos = ps.pos @ R.T + start
    ps.normal = ps.normal @ R.T
    return ps


def apply_annotations(name, links: list[Link], joints: list[Joint], geoms: list[Geom], ann: dict, source: str) -> HandModel:
    src = ann.get("_path", "annotations")
    names = {l.name: i for i, l in enumerate(links)}

    def link_of(n, where):
        if n not in names:
            raise CordexError(f"{src} {where}", f"hand has no link '{n}' (links: {', '.join(list(names)[:8])}...)")
        return names[n]

    rest = _rest_poses(links)
    palmar_default = ann.get("palmar", [0.0, -1.0, 0.0])
    fingers = [f for f in FINGERS if f in ann["fingers"]]
    unknown = set(ann["fingers"]) - set(FINGERS)
    if unknown:
        raise CordexError(src, f"unknown finger names {sorted(unknown)}; use {', '.join(FINGERS)}")
    tips, contacts = [], []
    for fi, f in enumerate(fingers):
        spec = ann["fingers"][f]
        ml = link_of(spec["middle"], f"finger '{f}' middle")
        dl = link_of(spec["distal"], f"finger '{f}' distal")
        tip = np.asarray(spec.get("tip"), dtype=float)
        if tip.shape != (3,):
            raise CordexError(f"{src} finger '{f}'", "needs \"tip\": [x, y, z] in the distal link frame")
        palmar = spec.get("palmar", palmar_default)
        r_d = _link_radius(dl, geoms, spec.get("radius", 0.008))
        r_m = _link_radius(ml, geoms, spec.get("radius", 0.008))
        d_in_m = (rest[ml].inverse() * rest[dl]).p
        tips.append(PointSet(np.array([dl]), tip[None], np.asarray(palmar, float)[None] / np.linalg.norm(palmar),
                             np.array([fi]), np.array([SEGMENTS.index("distal")]), np.zeros(1)))
        if ann.get("contacts", "auto") == "auto":
            mseg = capsule_contacts(ml, r_m, 1.0, fi, "middle")
            mseg.pos = np.concatenate([mseg.pos[:, :2], mseg.pos[:, 2:] * np.linalg.norm(d_in_m)], 1)
            contacts.append(_segment_points(mseg, [0, 0, 0], d_in_m, palmar))
            tip_axis = tip - r_d * np.asarray(palmar) / np.linalg.norm(palmar)
            dseg = capsule_contacts(dl, r_d, 1.0, fi, "distal", **DISTAL_PAD)
            dseg.pos = np.concatenate([dseg.pos[:, :2], dseg.pos[:, 2:] * np.linalg.norm(tip_axis)], 1)
            contacts.append(_segment_points(dseg, [0, 0, 0], tip_axis, palmar))
    if ann.get("contacts", "auto") != "auto":
        for k, c in enumerate(ann["contacts"]):
            f = c.get("finger")
            if f not in fingers:
                raise CordexError(f"{src} contacts[{k}]", f"finger '{f}' is not in \"fingers\"")
            contacts.append(PointSet(np.array([link_of(c["link"], f"contacts[{k}]")]), np.array([c["position"]], float),
                                     np.array([c.get("normal", palmar_default)], float), np.array([fingers.index(f)]),
                                     np.array([SEGMENTS.index(c.get("segment", "distal"))]), np.zeros(1)))
    aux = [PointSet(np.array([link_of(a["link"], f"aux[{k}]")]), np.array([a["position"]], float),
                    np.array([a.get("normal", [0, 0, 0])], float), np.array([-1]), np.array([-1]), np.zeros(1))
           for k, a in enumerate(ann.get("aux", []))]
    if ann.get("spheres", "auto") == "auto":
        spheres = []
        for g in geoms:
            if g.kind in ("capsule", "cylinder"):
                r, hh = g.size
                s = capsule_spheres(g.link, r, 2 * hh)
                s.pos = g.pose.apply(s.pos - np.array([0, 0, hh]))
            elif g.kind == "sphere":
                s = PointSet(np.array([g.link]), g.pose.p[None], np.zeros((1, 3)), np.array([-1]), np.array([-1]), np.array([g.size[0]]))
            else:
                s = PointSet(np.array([g.link]), g.pose.p[None], np.zeros((1, 3)), np.array([-1]), np.array([-1]), np.array([min(g.size)]))
            spheres.append(s)
    else:
        spheres = [PointSet(np.array([link_of(s["link"], f"spheres[{k}]")]), np.array([s["position"]], float), np.zeros((1, 3)),
                            np.array([-1]), np.array([-1]), np.array([float(s["radius"])])) for k, s in enumerate(ann["spheres"])]
    jnames = [j.name for j in joints]
    actuated = ann.get("actuated") or [j.name for j in joints if j.mimic is None]
    for n in actuated:
        if n not in jnames:
            raise CordexError(f"{src} actuated", f"hand has no joint '{n}'")
    jmap = {j.name: j for j in joints}
    open_pose, close = [], []
    for n in actuated:
        j = jmap[n]
        open_pose.append(float(np.clip(ann.get("open_pose", {}).get(n, 0.0), j.lower, j.upper)))
        mid = j.upper + j.lower
        default = 0.0 if abs(mid) < 0.1 * (j.upper - j.lower) else float(np.sign(mid))
        close.append(float(ann.get("close_direction", {}).get(n, default)))
    for key in ("open_pose", "close_direction"):
        for n in ann.get(key, {}):
            if n not in actuated:
                raise CordexError(f"{src} {key}", f"'{n}' is not an actuated joint")
    return HandModel(
        name=ann.get("name", name), links=links, joints=joints, actuated=list(actuated), geoms=geoms,
        fingers=tuple(fingers), fingertips=PointSet.concat(tips), contacts=PointSet.concat(contacts),
        aux=PointSet.concat(aux), spheres=PointSet.concat(spheres), open_pose=np.array(open_pose),
        close_direction=np.array(close), description=f"imported from {source}", source=source,
    )


def annotations_of(hand: HandModel) -> dict:
    """An annotation file describing ``hand`` exactly (explicit points), e.g. to accompany an export."""

    def pts(ps: PointSet, with_finger=False, with_radius=False):
        out = []
        for i in range(len(ps)):
            d = {"link": hand.links[ps.link[i]].name, "position": ps.pos[i].tolist()}
            if with_radius:
                d["radius"] = float(ps.radius[i])
            else:
                d["normal"] = ps.normal[i].tolist()
            if with_finger:
                d["finger"] = hand.fingers[ps.finger[i]]
                d["segment"] = SEGMENTS[ps.segment[i]]
            out.append(d)
        return out

    fingers = {}
    for fi, f in enumerate(hand.fingers):
        seg_links = {}
        for s in SEGMENTS:
            sel = (hand.contacts.finger == fi) & (hand.contacts.segment == SEGMENTS.index(s))
            seg_links[s] = hand.links[int(hand.contacts.link[sel][0])].name if sel.any() else hand.links[int(hand.fingertips.link[fi])].name
        fingers[f] = {"middle": seg_links["middle"], "distal": seg_links["distal"],
                      "tip": hand.fingertips.pos[fi].tolist(), "palmar": hand.fingertips.normal[fi].tolist()}
    return {
        "format": FORMAT, "version": VERSION, "name": hand.name, "fingers": fingers,
        "actuated": list(hand.actuated), "contacts": pts(hand.contacts, with_finger=True),
        "aux": pts(hand.aux), "spheres": pts(hand.spheres, with_radius=True),
        "open_pose": dict(zip(hand.actuated, hand.open_pose.tolist())),
        "close_direction": dict(zip(hand.actuated, hand.close_direction.tolist())),
    }
