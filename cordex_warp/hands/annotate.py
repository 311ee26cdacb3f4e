"""Annotated point sets derived from collision capsules.

A finger link whose collision shape is a capsule along its local +z axis, starting at the joint,
gets contact candidates on its palmar side (local -y by default; ``palmar`` names another side in the link's
xy plane, the one its flexion moves it towards), a fingertip pad near the end of the distal
link and self-penetration spheres along its axis. The built-in hands use these helpers, and so
does the annotation file of an imported hand when it asks for automatic points.
"""

from __future__ import annotations

import numpy as np

from .model import SEGMENTS, PointSet


def _ring_dir(angle_deg: float, palmar=np.array([0.0, -1.0, 0.0])) -> np.ndarray:
    """Unit direction in the link's xy plane, ``angle_deg`` away from the palmar direction."""
    a = np.deg2rad(angle_deg)
    side = np.array([1.0, 0.0, 0.0])
    return np.cos(a) * palmar + np.sin(a) * side


# Candidates on the distal link's pad: grasps touch it mostly near the tip and up to ~70 degrees
# to the side of the pad's centre line (measured on the Inspire spray-bottle and drill grasps: with
# only +-35 degrees at 25 / 60 % of the length, a distal link touching the trigger had its nearest
# candidate 3-8 mm off the surface).
DISTAL_PAD = {"fractions": (0.25, 0.5, 0.75), "angles": (-50.0, -25.0, 0.0, 25.0, 50.0)}


def _turn_to(palmar) -> np.ndarray:
    """The rotation about the link's z axis that takes the default palmar direction (local -y) to ``palmar``
    (a direction in the link's xy plane: where the link's flexion moves it)."""
    p = np.asarray(palmar, dtype=np.float64)
    if abs(p[2]) > 1e-9 or np.linalg.norm(p[:2]) < 1e-9:
        raise ValueError(f"palmar direction {list(p)} must lie in the link's xy plane")
    t = np.arctan2(p[0], -p[1])
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def capsule_contacts(
    link: int, radius: float, length: float, finger: int, segment: str,
    fractions=(0.3, 0.6, 0.9), angles=(-35.0, 0.0, 35.0), pad_angles=(), palmar=(0.0, -1.0, 0.0),
) -> PointSet:
    """Contact candidates on the palmar half of a capsule along +z from 0 to ``length``.

    ``pad_angles`` (degrees from the tip axis towards the palm) add points on the end cap. ``palmar``:
    the side the pad faces, in the link's xy plane (default local -y; the side the link's flexion moves it).
    """
    pos, nrm = [], []
    for f in fractions:
        for a in angles:
            d = _ring_dir(a)
            pos.append(np.array([0.0, 0.0, f * length]) + radius * d)
            nrm.append(d)
    for a in pad_angles:
        t = np.deg2rad(a)
        d = np.array([0.0, -np.sin(t), np.cos(t)])
        pos.append(np.array([0.0, 0.0, length]) + radius * d)
        nrm.append(d)
    n = len(pos)
    R = _turn_to(palmar)
    return PointSet(
        np.full(n, link, np.int32), np.array(pos) @ R.T, np.array(nrm) @ R.T,
        np.full(n, finger, np.int32), np.full(n, SEGMENTS.index(segment), np.int32), np.zeros(n),
    )


def fingertip_pad(link: int, radius: float, length: float, finger: int, angle_deg: float = 50.0,
                  palmar=(0.0, -1.0, 0.0)) -> PointSet:
    """The fingertip frame origin: a point on the distal cap, ``angle_deg`` from the tip axis towards ``palmar``."""
    t = np.deg2rad(angle_deg)
    d = _turn_to(palmar) @ np.array([0.0, -np.sin(t), np.cos(t)])
    return PointSet(
        np.array([link], np.int32), (np.array([0.0, 0.0, length]) + radius * d)[None], d[None],
        np.array([finger], np.int32), np.array([SEGMENTS.index("distal")], np.int32), np.zeros(1),
    )


def capsule_spheres(link: int, radius: float, length: float, finger: int = -1) -> PointSet:
    """Self-penetration keypoints along a capsule's axis, spaced about one radius apart."""
    n = max(2, int(np.ceil(length / radius)) + 1)
    z = np.linspace(0.0, length, n)
    pos = np.stack([np.zeros(n), np.zeros(n), z], axis=1)
    return PointSet(
        np.full(n, link, np.int32), pos, np.zeros((n, 3)), np.full(n, finger, np.int32),
        np.full(n, -1, np.int32), np.full(n, radius),
    )


def face_grid(link: int, center, u, v, normal, nu: int, nv: int, radius: float = 0.0) -> PointSet:
    """A grid of points on a planar face: centre, half-span vectors u and v, outward normal."""
    center, u, v = (np.asarray(x, dtype=np.float64) for x in (center, u, v))
    normal = np.asarray(normal, dtype=np.float64)
    normal = normal / np.linalg.norm(normal)
    pos = []
    for a in np.linspace(-1, 1, nu) if nu > 1 else [0.0]:
        for b in np.linspace(-1, 1, nv) if nv > 1 else [0.0]:
            pos.append(center + a * u + b * v)
    n = len(pos)
    return PointSet(
        np.full(n, link, np.int32), np.array(pos), np.tile(normal if radius == 0 else np.zeros(3), (n, 1)),
        np.full(n, -1, np.int32), np.full(n, -1, np.int32), np.full(n, radius),
    )
