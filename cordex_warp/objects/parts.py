"""Convex parts and their watertight, labelled union.

Every procedural object is a set of convex parts (boxes, rounded boxes, frusta, capsules,
ellipsoids), each with a name, a region label (functional / avoid / none) and a colour. The
visual mesh is their boolean union, computed by manifold3d, which is watertight by
construction; manifold3d keeps the original part of every output triangle, so per-face labels
survive the union exactly. Because the parts are convex they are also an exact convex
decomposition for collision: USD stores them as convex-hull colliders.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CordexError

SEGMENTS = 40  # circle resolution of round parts


@dataclass
class Part:
    name: str
    points: np.ndarray  # (K, 3) points whose convex hull is the part
    region: str | None = None  # e.g. "functional_trigger", "avoid_bit"
    color: tuple = (0.6, 0.6, 0.6)


def _frame(axis) -> np.ndarray:
    """Rotation whose z column is ``axis``."""
    z = np.asarray(axis, float)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def rot(axis, angle: float) -> np.ndarray:
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def box(center, half, R=None) -> np.ndarray:
    c = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float) * np.asarray(half, float)
    return c @ (np.eye(3) if R is None else R).T + np.asarray(center, float)


def _sphere_pts(r: float, n: int = 10) -> np.ndarray:
    th = np.linspace(0, np.pi, n // 2 + 1)
    ph = np.linspace(0, 2 * np.pi, n, endpoint=False)
    t, p = np.meshgrid(th, ph)
    return r * np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)


def rounded_box(center, half, radius: float, R=None) -> np.ndarray:
    half = np.asarray(half, float)
    radius = float(min(radius, 0.95 * half.min()))
    inner = box((0, 0, 0), half - radius)
    pts = (inner[:, None, :] + _sphere_pts(radius)[None]).reshape(-1, 3)
    return pts @ (np.eye(3) if R is None else R).T + np.asarray(center, float)


def frustum(p0, p1, r0: float, r1: float, segments: int = SEGMENTS, squash: float = 1.0) -> np.ndarray:
    """Circular (or, with ``squash`` != 1, elliptical) frustum from p0 (radius r0) to p1 (r1)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    F = _frame(p1 - p0)
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), squash * np.sin(a), np.zeros_like(a)], 1)
    return np.concatenate([p0 + r0 * ring @ F.T, p1 + r1 * ring @ F.T]) if r0 > 0 and r1 > 0 else (
        np.concatenate([p0 + r0 * ring @ F.T, p1[None]]) if r0 > 0 else np.concatenate([p0[None], p1 + r1 * ring @ F.T]))


def capsule(p0, p1, r: float) -> np.ndarray:
    s = _sphere_pts(r, 16)
    return np.concatenate([np.asarray(p0, float) + s, np.asarray(p1, float) + s])


def ellipsoid(center, radii, R=None, n: int = 24) -> np.ndarray:
    return (_sphere_pts(1.0, n) * np.asarray(radii, float)) @ (np.eye(3) if R is None else R).T + np.asarray(center, float)


def part_mesh(part: Part):
    """The convex hull of a part as (vertices, faces), outward-facing triangles."""
    import manifold3d

    m = manifold3d.Manifold.hull_points(np.asarray(part.points, np.float64))
    if m.is_empty():
        raise CordexError(f"part '{part.name}'", "degenerate part (flat or empty hull)")
    mesh = m.to_mesh()
    return np.asarray(mesh.vert_properties[:, :3], np.float64), np.asarray(mesh.tri_verts, np.int64)


def union(parts: list[Part]):
    """Boolean union of the parts: (vertices, faces, face_part) with face_part indexing ``parts``."""
    import manifold3d

    ms, ids = [], {}
    for i, p in enumerate(parts):
        m = manifold3d.Manifold.hull_points(np.asarray(p.points, np.float64))
        if m.is_empty():
            raise CordexError(f"part '{p.name}'", "degenerate part (flat or empty hull)")
        m = m.as_original()
        ids[m.original_id()] = i
        ms.append(m)
    u = manifold3d.Manifold.batch_boolean(ms, manifold3d.OpType.Add)
    mesh = u.to_mesh()
    v = np.asarray(mesh.vert_properties[:, :3], np.float64)
    f = np.asarray(mesh.tri_verts, np.int64)
    face_part = np.full(len(f), -1, np.int64)
    run_index = np.asarray(mesh.run_index) // 3
    for k, oid in enumerate(mesh.run_original_id):
        face_part[run_index[k]: run_index[k + 1]] = ids[int(oid)]
    if (face_part < 0).any():
        raise CordexError("union", "lost the part of some triangles")
    return _outer_shell(v, f, face_part, [p.name for p in parts])


def _outer_shell(v, f, face_part, names, max_lost: float = 0.005):
    """Keep the largest shell of a union: drops internal voids and slivers (< 0.5 % of the volume)."""
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    comps = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(f)), min_len=1)
    if len(comps) == 1:
        return v, f, face_part
    vols = []
    for c in comps:
        tri = v[f[c]]
        vols.append(float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0))
    keep = int(np.argmax(vols))
    lost = sum(abs(x) for i, x in enumerate(vols) if i != keep)
    if lost > max_lost * vols[keep]:
        raise CordexError("union", f"parts form {len(comps)} separate pieces: {names}")
    faces = np.sort(comps[keep])
    used = np.unique(f[faces])
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f[faces]], face_part[faces]
