"""Object geometry on a Warp device: a BVH mesh per object plus sampled surface points.

:class:`ObjectBatch` holds one or more objects for batched kernels: ``mesh_ids[o]`` is the
``wp.Mesh`` of object ``o`` (closest point, signed distance and normal queries) and
``samples[o, s]`` / ``sample_normals[o, s]`` are ``S`` farthest-point surface samples with outward
normals (the penetration term tests them against the hand's collision primitives).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .errors import CordexError


def farthest_point_sampling(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Indices of ``n`` farthest-point samples of ``points`` (greedy, starting at ``start``).

    Distances in float64 as ``sqrt((dx dx + dy dy) + dz dz)`` (what ``np.linalg.norm`` of a row of
    three sums), on the coordinates as three contiguous arrays with preallocated buffers: about six
    times faster than a norm along the short axis, with the same picks (tests/test_verify.py)."""
    points = np.asarray(points, np.float64)
    if n >= len(points):
        return np.arange(len(points))
    x, y, z = (np.ascontiguousarray(points[:, k]) for k in range(3))
    a, b = np.empty_like(x), np.empty_like(x)

    def dist(j, out):
        np.subtract(x, x[j], out=a)
        np.multiply(a, a, out=a)
        np.subtract(y, y[j], out=b)
        np.multiply(b, b, out=b)
        np.add(a, b, out=a)
        np.subtract(z, z[j], out=b)
        np.multiply(b, b, out=b)
        np.add(a, b, out=a)
        return np.sqrt(a, out=out)

    idx = np.empty(n, np.int64)
    idx[0] = start
    d = dist(start, np.empty_like(x))
    e = np.empty_like(x)
    for i in range(1, n):
        idx[i] = int(np.argmax(d))
        np.minimum(d, dist(idx[i], e), out=d)
    return idx


def surface_samples(vertices, faces, n: int, seed: int = 0, oversample: int = 8, face_mask=None):
    """``n`` well-spread surface points (FPS over area-weighted random samples) and their normals."""
    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if face_mask is not None:
        area = area * np.asarray(face_mask, bool)
    if area.sum() <= 0:
        raise CordexError("surface sampling", "no surface area to sample")
    normals = cross / np.maximum(2 * area[:, None], 1e-30)
    rng = np.random.default_rng(seed)
    m = max(n * oversample, n)
    fi = rng.choice(len(f), size=m, p=area / area.sum())
    r1, r2 = rng.random(m), rng.random(m)
    s = np.sqrt(r1)
    pts = tri[fi, 0] * (1 - s)[:, None] + tri[fi, 1] * (s * (1 - r2))[:, None] + tri[fi, 2] * (s * r2)[:, None]
    keep = farthest_point_sampling(pts, n)
    return pts[keep], normals[fi[keep]], fi[keep]


def object_mesh(asset, device=None) -> wp.Mesh:
    """The ``wp.Mesh`` (BVH, object frame) of an asset's surface (inside tests cast rays: no winding-number data)."""
    if asset.vertices is None or len(asset.vertices) == 0 or len(asset.faces) == 0:
        raise CordexError(f"object '{asset.name}'", "has no mesh")
    device = wp.get_device(device)
    return wp.Mesh(points=wp.array(np.asarray(asset.vertices, np.float32), dtype=wp.vec3, device=device),
                   indices=wp.array(np.asarray(asset.faces, np.int32).reshape(-1), dtype=wp.int32, device=device))


BOX_SLACK = 1.0e-6  # metres: the bounding boxes' margin over the float32 vertices


@dataclass
class ObjectBatch:
    """Several objects on one device, for kernels batched over (grasp, object)."""

    device: object
    names: list[str]
    meshes: list  # wp.Mesh, kept alive here
    mesh_ids: wp.array  # (O,) uint64
    samples: wp.array  # (O, S) vec3, object frame
    sample_normals: wp.array  # (O, S) vec3
    radius: np.ndarray  # (O,) bounding radius about the origin
    box_lo: wp.array  # (O,) vec3: each mesh's axis-aligned bounding box, object frame (a sliver larger than its vertices')
    box_hi: wp.array
    vertices: list  # host copies, for references and metrics
    faces: list

    @property
    def num_objects(self) -> int:
        return len(self.names)

    @property
    def num_samples(self) -> int:
        return self.samples.shape[1]

    @staticmethod
    def from_assets(assets, device=None, num_samples: int = 2048, seed: int = 0) -> "ObjectBatch":
        device = wp.get_device(device)
        meshes, samples, normals, radius, box = [], [], [], [], []
        for a in assets:
            meshes.append(object_mesh(a, device))
            p, n, _ = surface_samples(a.vertices, a.faces, num_samples, seed)
            samples.append(p)
            normals.append(n)
            radius.append(float(np.linalg.norm(a.vertices, axis=1).max()))
            v = np.asarray(a.vertices, np.float32).astype(np.float64)  # the mesh's own (float32) points
            box.append((v.min(0) - BOX_SLACK, v.max(0) + BOX_SLACK))
        lo, hi = (np.array([b[k] for b in box], np.float32).reshape(-1, 3) for k in (0, 1))
        return ObjectBatch(
            device=device, names=[a.name for a in assets], meshes=meshes,
            mesh_ids=wp.array(np.array([m.id for m in meshes], np.uint64), dtype=wp.uint64, device=device),
            samples=wp.array(np.stack(samples).astype(np.float32), dtype=wp.vec3, device=device),
            sample_normals=wp.array(np.stack(normals).astype(np.float32), dtype=wp.vec3, device=device),
            radius=np.array(radius),
            box_lo=wp.array(lo, dtype=wp.vec3, device=device), box_hi=wp.array(hi, dtype=wp.vec3, device=device),
            vertices=[np.asarray(a.vertices) for a in assets], faces=[np.asarray(a.faces) for a in assets],
        )
