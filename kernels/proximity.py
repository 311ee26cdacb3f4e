"""Primitive distances, push forces for the verification stage, and finger closing for adaptation.

Exact signed distances to capsules, boxes, spheres and cylinders and the primitives' core points
(the per-world region and inside-depth queries built on them are in :mod:`.verify_worlds`); the
verification stage's push forces; and, for the adaptation stage, the clearance to an object mesh of what each
actuator moves and a closing step that advances every actuator whose links do not yet touch. All poses are Newton body
transforms (``wp.transform``: position, quaternion xyzw).
"""

from __future__ import annotations

import warp as wp

from .losses import GEOM_BOX, GEOM_CAPSULE, GEOM_CYLINDER, GEOM_SPHERE

BIG = 1.0e6


@wp.func
def primitive_signed_distance(kind: int, size: wp.vec3, x: wp.vec3):
    """Exact signed distance (negative inside) of ``x`` given in the primitive's frame.

    Capsule: size = (radius, half length along z); sphere: (radius); cylinder: (radius, half
    length); box: half extents.
    """
    d = float(0.0)
    if kind == GEOM_CAPSULE:
        z = wp.clamp(x[2], -size[1], size[1])
        diff = x - wp.vec3(0.0, 0.0, z)
        d = wp.sqrt(wp.dot(diff, diff) + 1.0e-18) - size[0]
    elif kind == GEOM_SPHERE:
        d = wp.sqrt(wp.dot(x, x) + 1.0e-18) - size[0]
    elif kind == GEOM_CYLINDER:
        qr = wp.sqrt(x[0] * x[0] + x[1] * x[1] + 1.0e-18) - size[0]
        qz = wp.abs(x[2]) - size[1]
        outside2 = wp.vec2(wp.max(qr, 0.0), wp.max(qz, 0.0))
        d = wp.length(outside2) + wp.min(wp.max(qr, qz), 0.0)
    elif kind == GEOM_BOX:
        e = wp.vec3(wp.abs(x[0]) - size[0], wp.abs(x[1]) - size[1], wp.abs(x[2]) - size[2])
        outside3 = wp.vec3(wp.max(e[0], 0.0), wp.max(e[1], 0.0), wp.max(e[2], 0.0))
        d = wp.length(outside3) + wp.min(wp.max(e[0], wp.max(e[1], e[2])), 0.0)
    return d


@wp.kernel
def _push_forces(
    # Model:
    bodies_per_world: int,
    object_body: int,
    # Data in:
    force: wp.array(dtype=wp.vec3),  # (world,) world-frame force on the object
    # Data out:
    body_f: wp.array(dtype=wp.spatial_vector),
):
    b = wp.tid()
    w = b // bodies_per_world
    f = wp.spatial_vector(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    if b - w * bodies_per_world == object_body:
        v = force[w]
        f = wp.spatial_vector(v[0], v[1], v[2], 0.0, 0.0, 0.0)
    body_f[b] = f


def push_forces(bodies_per_world: int, object_body: int, force, body_f):
    """Write ``body_f``: the per-world force on each object's centre of mass, zero elsewhere."""
    wp.launch(_push_forces, dim=body_f.shape[0], inputs=[bodies_per_world, object_body, force], outputs=[body_f],
              device=body_f.device)


# ----------------------------------------------------------------------------------- finger closing (adapt)
CORE_POINTS = 14  # points per primitive: along a capsule's axis; a box's 8 corners and 6 face centres


@wp.func
def primitive_core_point(kind: int, size: wp.vec3, k: int):
    """The k-th of CORE_POINTS points of a primitive's core (primitive frame) and the radius around it."""
    p = wp.vec3(0.0, 0.0, 0.0)
    r = float(0.0)
    if kind == GEOM_CAPSULE or kind == GEOM_CYLINDER:
        t = float(k) / float(CORE_POINTS - 1)
        p = wp.vec3(0.0, 0.0, (2.0 * t - 1.0) * size[1])
        r = size[0]
    elif kind == GEOM_SPHERE:
        r = size[0]
    elif kind == GEOM_BOX:
        if k < 8:
            sx = float(1 - 2 * (k % 2))
            sy = float(1 - 2 * ((k // 2) % 2))
            sz = float(1 - 2 * (k // 4))
            p = wp.vec3(sx * size[0], sy * size[1], sz * size[2])
        else:
            a = (k - 8) // 2
            s = float(1 - 2 * ((k - 8) % 2))
            if a == 0:
                p = wp.vec3(s * size[0], 0.0, 0.0)
            elif a == 1:
                p = wp.vec3(0.0, s * size[1], 0.0)
            else:
                p = wp.vec3(0.0, 0.0, s * size[2])
    return p, r


CLEARANCE_RANGE = 0.1  # metres: clearances are measured up to this (farther counts as this far)


@wp.kernel
def _actuator_clearance(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    geom_link: wp.array(dtype=wp.int32),
    geom_kind: wp.array(dtype=wp.int32),
    geom_pose: wp.array(dtype=wp.transform),
    geom_size: wp.array(dtype=wp.vec3),
    geom_moved_by: wp.array2d(dtype=wp.int32),  # (geom, actuator): 1 if the actuator moves the geom
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    link_pose: wp.array2d(dtype=wp.transform),
    # Data out:
    dist: wp.array2d(dtype=float),  # (grasp, actuator), initialised to BIG
):
    n, g, k = wp.tid()
    p, r = primitive_core_point(geom_kind[g], geom_size[g], k)
    X = wp.transform_multiply(link_pose[n, geom_link[g]], geom_pose[g])
    x = wp.transform_point(X, p)
    # a bounded query with the face-normal sign: cheap, and exact where it matters (near the surface);
    # a core point deeper inside than the range counts as clear (only a start already deep in the object)
    mesh = mesh_ids[grasp_object[n]]
    d = float(CLEARANCE_RANGE)
    q = wp.mesh_query_point_sign_normal(mesh, x, CLEARANCE_RANGE)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        d = wp.min(q.sign * wp.length(x - c) - r, CLEARANCE_RANGE)
    for a in range(geom_moved_by.shape[1]):
        if geom_moved_by[g, a] != 0:
            wp.atomic_min(dist, n, a, d)


@wp.kernel
def _advance_fingers(
    # Model:
    close_direction: wp.array(dtype=float),
    lever: wp.array(dtype=float),  # per actuator: bound on how fast what it and its co-movers move (m/rad)
    lower: wp.array(dtype=float),
    upper: wp.array(dtype=float),
    min_step: float,
    gap: float,
    # Data in:
    dist: wp.array2d(dtype=float),
    # Data out:
    q: wp.array2d(dtype=float),
    backed: wp.array2d(dtype=float),  # (grasp, actuator): the last back-off step taken (0: none)
    backed_from: wp.array2d(dtype=float),  # the clearance before it
    frozen: wp.array2d(dtype=wp.int32),  # 1: this actuator stays where it is
):
    n, a = wp.tid()
    c = close_direction[a]
    if c != 0.0 and frozen[n, a] == 0:  # only the closing actuators move
        d = dist[n, a]
        b = backed[n, a]
        backed[n, a] = 0.0
        if b != 0.0 and d < backed_from[n, a]:
            # backing off went deeper (the object is behind the finger, not in front): undo it and stop
            q[n, a] = wp.clamp(q[n, a] - b, lower[a], upper[a])
            frozen[n, a] = 1
        elif d > gap:
            # conservative advancement: no core point moves farther than the clearance left over the gap
            step = wp.max((d - gap) / lever[a], min_step)
            q[n, a] = wp.clamp(q[n, a] + step * c, lower[a], upper[a])
        elif d < 0.0:
            # penetrating: back off towards the gap, by no more than the depth plus the gap
            step = wp.max((gap - d) / lever[a], min_step)
            q0 = q[n, a]
            q[n, a] = wp.clamp(q0 - step * c, lower[a], upper[a])
            backed[n, a] = q[n, a] - q0
            backed_from[n, a] = d


def actuator_clearance(mesh_ids, geoms: dict, grasp_object, link_pose, dist):
    """Fill ``dist`` (grasp, actuator) with the closest signed distance (up to ``CLEARANCE_RANGE``) to
    the grasp's object mesh of the primitives each actuator moves."""
    n, dev = link_pose.shape[0], link_pose.device
    dist.fill_(BIG)
    wp.launch(_actuator_clearance, dim=(n, geoms["link"].shape[0], CORE_POINTS),
              inputs=[mesh_ids, geoms["link"], geoms["kind"], geoms["pose"], geoms["size"], geoms["moved_by"], grasp_object,
                      link_pose], outputs=[dist], device=dev)
    return dist


def advance_fingers(tables: dict, dist, min_step: float, gap: float, q, backed, backed_from, frozen):
    """One closing step: every closing actuator whose moved primitives are all farther than ``gap``
    from the object advances along its closing direction by the clearance left over the gap divided
    by its lever bound (``tables["lever"]``, see :func:`closing_levers`), at least ``min_step``; one
    whose primitives are inside the object moves back by the depth plus the gap over the same bound,
    and if that leaves it deeper (the object lies behind the finger) the step is undone and the
    actuator stays (``frozen``). ``backed``, ``backed_from`` (zeros) and ``frozen`` (zeros), all
    (grasp, actuator), carry this between steps."""
    wp.launch(_advance_fingers, dim=q.shape, inputs=[tables["close_direction"], tables["lever"], tables["lower"], tables["upper"],
              float(min_step), float(gap), dist], outputs=[q, backed, backed_from, frozen], device=q.device)
