"""Grasp energy terms, batched over grasps (each grasp on one object of an ObjectBatch).

All terms are per grasp, written into ``terms[n, t]`` (see ``TERMS``) and differentiable with
``wp.Tape`` with respect to the root pose and joint angles through :mod:`.fk`:

* ``prior``  sum over fingers with a target of ``w_f (|h - o|^2 + alpha (1 - n_h . n_o))``: ``w_f`` the
  finger's weight on its object (1, or ``designated_weight`` for the object's designated fingers), ``h`` the
  finger's resolved hand contact point, ``n_h`` its *inward* normal (minus the outward normal of
  the finger surface, so a perfect contact has ``n_h = n_o``), ``o``/``n_o`` the resolved object
  candidate and its outward normal; where the finger has a robust scale ``s`` (``prior_scale``
  squared, for the fingers not designated) its bracket ``x`` counts ``s (1 + log(x / s))`` where ``x > s``:
  quadratic near the target, a pull fading as 1 / distance beyond, so that a target out of reach stops
  dragging the hand;
* ``stab``   sum over fingers of the distance of ``h`` to the nearest object surface point;
* ``aux``    mean distance of the auxiliary (palm) points to the nearest surface point;
* ``joint``  L1 violation of the joint limits;
* ``pen``    object surface samples inside the hand's capsules/boxes (sum of depths) plus hand
  keypoint spheres inside the object (sum of ``r - signed distance`` where positive; the built-in
  hands' spheres include radius-0 points on the palm's face). Inside/outside is decided on
  detached copies without adjoint (the samples' hit masks; for the spheres the signed
  distance, queried only where the bound from the sphere's last query (its anchor: the signed distance is
  1-Lipschitz) leaves the answer open), so the backward pass touches only penetrating pairs;
* ``spen``   sum over sphere pairs of ``max(0, r_i + r_j - |p_i - p_j|)``;
* ``fc``     a force-closure residual in the spirit of DexGraspNet's ``E_fc``: unit forces along the
  inward normals ``n_i`` of the contacts (every finger's resolved hand point, and the palm's centre
  point with weight ``w_palm``), ``|sum_i w_i n_i|^2 + |sum_i w_i (x_i - c) x n_i|^2 / L^2`` (``c``
  the weighted centroid of the contacts, ``L`` a length scale): zero when the fingers and the palm
  push against each other in balance, large when they all press from one side;
* ``pre``    the ``pen`` term of the pre-grasp: the same hand with its closing joints opened a fraction
  (``pre_fraction``) of the way towards the open pose, where the verifier starts closing from: a
  finger whose back enters the object as it opens throws the object at the start of the simulation.
  Skipped (zero) when its weight is zero;
* ``touch``  sum over the fingers without a target of the distance to the nearest object surface point of
  the finger's closest contact candidate (its middle and distal links' candidates; the closest one is
  chosen on the detached copy, then its distance is differentiable): every free finger (the thumb on a
  drill, say) pulled onto the object by the point that touches first, where ``stab`` pulls the finger's
  resolved point, a random candidate. Skipped (zero) when its weight is zero;
* ``sqz``    the squeeze balance: how much of the fingers' push as the hand closes nothing opposes. Each
  finger whose closest contact candidate is within ``squeeze_contact`` of the surface (chosen on the
  detached copy) pushes along that candidate's pad normal ``n_i`` (the finger surface's outward normal,
  into the object) by the rate it approaches
  as the closing joints move from the pre-grasp to the grasp, ``f_i = max(0, (x_i - x_i^pre) . n_i)``
  (metres, the verifier's closing, which goes on past the grasp); the palm's touching points react
  along their mean normal ``n_p`` with any magnitude >= 0: ``R = F + max(0, -F . n_p) n_p``,
  ``F = sum_i f_i n_i``; the term is ``|R| / (sum_i f_i + floor)``: 0 when the thumb opposes the
  fingers (or the palm takes their push), 1 when they all push one way. Skipped (zero) when its
  weight is zero.

The total is ``sum_t weight_t * terms[n, t]``. The plain reference is
:mod:`cordex_warp.adapt_reference` (torch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .fk import FKData, HandArrays, forward_kinematics

TERMS = ("prior", "stab", "aux", "joint", "pen", "spen", "fc", "pre", "touch", "sqz")
T_PRIOR, T_STAB, T_AUX, T_JOINT, T_PEN, T_SPEN, T_FC, T_PRE, T_TOUCH, T_SQZ = range(10)
GEOM_CAPSULE, GEOM_BOX, GEOM_SPHERE, GEOM_CYLINDER = 0, 1, 2, 3
GEOM_KINDS = {"capsule": GEOM_CAPSULE, "box": GEOM_BOX, "sphere": GEOM_SPHERE, "cylinder": GEOM_CYLINDER}
MAX_QUERY = 1.0e3  # metres: closest-point queries always find the surface
# rays of the inside test (ray-cast parity, majority vote): on every generated category (default and held-out seeds)
# and the YCB drill scan's raw mesh it gives the winding number's sign at each of 570,000 points within 3 mm of the
# surface or about 1 mm of a vertex, for a quarter to a third of the winding number's cost per query (CPU; NOTES_adapt.md)
PARITY_RAYS = 3


@wp.func
def surface_distance(mesh: wp.uint64, p: wp.vec3):
    q = wp.mesh_query_point_no_sign(mesh, p, MAX_QUERY)
    d = float(0.0)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        diff = p - c
        d = wp.sqrt(wp.dot(diff, diff) + 1.0e-12)
    return d


@wp.func
def closest_candidate(mesh: wp.uint64, point_pos: wp.array2d(dtype=wp.vec3), n: int, start: int, end: int,
                      cand_idx: wp.array(dtype=wp.int32)):
    """The hand point index among ``cand_idx[start:end]`` (a finger's contact candidates) of grasp
    ``n`` closest to the surface (the first of equals) and its distance; -1 and ``MAX_QUERY`` where
    the finger has none."""
    best = float(MAX_QUERY)
    best_i = int(-1)
    for i in range(start, end):
        d = surface_distance(mesh, point_pos[n, cand_idx[i]])
        if d < best:
            best = d
            best_i = cand_idx[i]
    return best_i, best


@wp.func
def signed_distance(mesh: wp.uint64, p: wp.vec3):
    """Distance to the surface, negative inside (sign by ray-cast parity, PARITY_RAYS rays voting: exact on
    watertight meshes, which every object asset is checked to be)."""
    q = wp.mesh_query_point_sign_parity(mesh, p, MAX_QUERY, PARITY_RAYS, 0.1)
    d = float(0.0)
    if q.result:
        c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        diff = p - c
        d = q.sign * wp.sqrt(wp.dot(diff, diff) + 1.0e-12)
    return d


@wp.func
def primitive_depth(kind: int, size: wp.vec3, x: wp.vec3):
    """Penetration depth (> 0 inside) of point ``x`` given in the primitive's frame."""
    depth = float(0.0)
    if kind == GEOM_CAPSULE:
        z = wp.clamp(x[2], -size[1], size[1])
        diff = x - wp.vec3(0.0, 0.0, z)
        depth = size[0] - wp.sqrt(wp.dot(diff, diff) + 1.0e-12)
    elif kind == GEOM_SPHERE:
        depth = size[0] - wp.sqrt(wp.dot(x, x) + 1.0e-12)
    elif kind == GEOM_CYLINDER:
        radial = size[0] - wp.sqrt(x[0] * x[0] + x[1] * x[1] + 1.0e-12)
        axial = size[1] - wp.abs(x[2])
        depth = wp.min(radial, axial)
    else:
        depth = wp.min(wp.min(size[0] - wp.abs(x[0]), size[1] - wp.abs(x[1])), size[2] - wp.abs(x[2]))
    return depth


@wp.func
def geom_point_depth(link_X: wp.transform, geom_X: wp.transform, kind: int, size: wp.vec3, x: wp.vec3):
    """Penetration depth of world point ``x`` in a primitive at ``link_X * geom_X``."""
    X = wp.transform_multiply(link_X, geom_X)
    return primitive_depth(kind, size, wp.transform_point(wp.transform_inverse(X), x))


@wp.kernel
def _contact_terms(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    cand_pos: wp.array3d(dtype=wp.vec3),
    cand_normal: wp.array3d(dtype=wp.vec3),
    cand_weight: wp.array2d(dtype=float),
    cand_scale: wp.array2d(dtype=float),
    alpha: float,
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    hand_sel: wp.array2d(dtype=wp.int32),
    obj_sel: wp.array2d(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    point_normal: wp.array2d(dtype=wp.vec3),
    # Data out:
    terms: wp.array2d(dtype=float),
):
    n, f = wp.tid()
    o = grasp_object[n]
    hp = hand_sel[n, f]
    h = point_pos[n, hp]
    wp.atomic_add(terms, n, T_STAB, surface_distance(mesh_ids[o], h))
    k = obj_sel[n, f]
    if k >= 0:
        d = h - cand_pos[o, f, k]
        nh = -point_normal[n, hp]
        x = wp.dot(d, d) + alpha * (1.0 - wp.dot(nh, cand_normal[o, f, k]))
        s = cand_scale[o, f]
        if s > 0.0 and x > s:  # robust beyond the scale: s (1 + log(x / s)), a pull fading as 1 / distance
            x = s * (1.0 + wp.log(x / s))
        wp.atomic_add(terms, n, T_PRIOR, cand_weight[o, f] * x)


@wp.kernel
def _aux_terms(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    aux_start: int,
    inv_count: float,
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    # Data out:
    terms: wp.array2d(dtype=float),
):
    n, a = wp.tid()
    d = surface_distance(mesh_ids[grasp_object[n]], point_pos[n, aux_start + a])
    wp.atomic_add(terms, n, T_AUX, d * inv_count)


@wp.kernel
def _joint_terms(
    # Model:
    lower: wp.array(dtype=float),
    upper: wp.array(dtype=float),
    # Data in:
    q: wp.array2d(dtype=float),
    # Data out:
    terms: wp.array2d(dtype=float),
):
    n, j = wp.tid()
    v = wp.max(q[n, j] - upper[j], 0.0) + wp.max(lower[j] - q[n, j], 0.0)
    if v > 0.0:
        wp.atomic_add(terms, n, T_JOINT, v)


MASK_GEOMS = 30  # primitives 0-29 have their own bit in a sample's hit mask; bit 30: "one of the others"


@wp.func
def primitive_bound(kind: int, size: wp.vec3):
    """Radius of a sphere about the primitive's origin that holds every point of it."""
    r = float(0.0)
    if kind == GEOM_CAPSULE:
        r = size[0] + size[1]
    elif kind == GEOM_SPHERE:
        r = size[0]
    elif kind == GEOM_CYLINDER:
        r = wp.sqrt(size[0] * size[0] + size[1] * size[1])
    else:
        r = wp.length(size)
    return r


BOUND_SLACK = 1.0e-5  # metres (and the same relative): float32 round-off allowance of the bounding spheres


@wp.kernel(enable_backward=False)
def _geom_frames(
    # Model:
    geom_link: wp.array(dtype=wp.int32),
    geom_kind: wp.array(dtype=wp.int32),
    geom_pose: wp.array(dtype=wp.transform),
    geom_size: wp.array(dtype=wp.vec3),
    # Data in:
    link_pose_detached: wp.array2d(dtype=wp.transform),
    # Data out:
    geom_inv: wp.array2d(dtype=wp.transform),  # (grasp, geom) world -> primitive frame
    geom_bound: wp.array2d(dtype=wp.vec4),  # (grasp, geom) world centre, squared bounding radius (with slack)
):
    n, g = wp.tid()
    X = wp.transform_multiply(link_pose_detached[n, geom_link[g]], geom_pose[g])
    geom_inv[n, g] = wp.transform_inverse(X)
    c = wp.transform_get_translation(X)
    r = primitive_bound(geom_kind[g], geom_size[g]) * (1.0 + BOUND_SLACK) + BOUND_SLACK
    geom_bound[n, g] = wp.vec4(c[0], c[1], c[2], r * r)


@wp.kernel(enable_backward=False)
def _object_in_hand_hits(
    # Model:
    geom_kind: wp.array(dtype=wp.int32),
    geom_size: wp.array(dtype=wp.vec3),
    num_geoms: int,
    samples: wp.array2d(dtype=wp.vec3),
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    geom_inv: wp.array2d(dtype=wp.transform),
    geom_bound: wp.array2d(dtype=wp.vec4),
    # Data out:
    hits: wp.array2d(dtype=wp.int32),  # (grasp, sample): bit g set if sample is inside primitive g
):
    # A sample outside a primitive's bounding sphere is outside the primitive: most pairs stop at that test
    # (a few flops) instead of the primitive's own (a transform and a distance)
    n, s = wp.tid()
    x = samples[grasp_object[n], s]
    bits = int(0)
    for g in range(num_geoms):
        b = geom_bound[n, g]
        dx = x - wp.vec3(b[0], b[1], b[2])
        if wp.dot(dx, dx) < b[3]:
            if primitive_depth(geom_kind[g], geom_size[g], wp.transform_point(geom_inv[n, g], x)) > 0.0:
                bits = bits | (1 << wp.min(g, MASK_GEOMS))
    hits[n, s] = bits


@wp.kernel
def _object_in_hand_terms(
    # Model:
    geom_link: wp.array(dtype=wp.int32),
    geom_kind: wp.array(dtype=wp.int32),
    geom_pose: wp.array(dtype=wp.transform),
    geom_size: wp.array(dtype=wp.vec3),
    num_geoms: int,
    samples: wp.array2d(dtype=wp.vec3),
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    link_pose: wp.array2d(dtype=wp.transform),
    link_pose_detached: wp.array2d(dtype=wp.transform),
    hits: wp.array2d(dtype=wp.int32),
    term: int,
    # Data out:
    terms: wp.array2d(dtype=float),
):
    # the inside test ran in _object_in_hand_hits (no adjoint); only the (few) penetrating pairs read
    # the differentiable pose, so the backward pass is cheap for the many samples clear of the hand
    n, s = wp.tid()
    bits = hits[n, s]
    if bits != 0:
        x = samples[grasp_object[n], s]
        for g in range(num_geoms):
            inside = False
            if g < MASK_GEOMS:
                inside = ((bits >> g) & 1) != 0
            elif ((bits >> MASK_GEOMS) & 1) != 0:
                inside = geom_point_depth(link_pose_detached[n, geom_link[g]], geom_pose[g], geom_kind[g], geom_size[g], x) > 0.0
            if inside:
                depth = geom_point_depth(link_pose[n, geom_link[g]], geom_pose[g], geom_kind[g], geom_size[g], x)
                wp.atomic_add(terms, n, term, depth)


FAR_ANCHOR = 1.0e15  # metres: the position of an anchor not yet set (its bound is never decisive)
ANCHOR_TOL = 2.0e-6  # metres: float32 round-off allowance of the anchored bounds (positions ~1 m)
NO_ANCHOR = wp.vec4(FAR_ANCHOR, FAR_ANCHOR, FAR_ANCHOR, 0.0)  # an anchor not yet set


@wp.func
def box_distance(lo: wp.vec3, hi: wp.vec3, x: wp.vec3):
    """Distance from ``x`` to the axis-aligned box [lo, hi] (0 inside it)."""
    e = wp.max(wp.max(lo - x, x - hi), wp.vec3(0.0, 0.0, 0.0))
    return wp.length(e)


@wp.kernel(enable_backward=False)
def _sphere_inside(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    box_lo: wp.array(dtype=wp.vec3),  # (object,) bounding boxes, object frame
    box_hi: wp.array(dtype=wp.vec3),
    sphere_start: int,
    point_radius: wp.array(dtype=float),
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    point_pos_detached: wp.array2d(dtype=wp.vec3),
    # Data out:
    sphere_anchor: wp.array2d(dtype=wp.vec4),  # (x, y, z, signed distance) of the sphere's last exact query
    sphere_sign: wp.array2d(dtype=float),  # -1 centre inside, +1 outside, 0 sphere clear of the object
):
    # The signed distance sd is 1-Lipschitz, so the last exact query at the anchor a bounds it here:
    # sd(a) - |x - a| <= sd(x) <= sd(a) + |x - a|. The optimiser moves a sphere a fraction of a
    # millimetre to a few millimetres a step, so most spheres' answer (clear / inside / outside but
    # overlapping) is already decided by the bound; only the rest take the exact signed-distance query
    # and become the new anchor. The same answer as querying every sphere wherever the signed
    # distance is 1-Lipschitz, i.e. on watertight meshes (every object asset is checked watertight).
    n, i = wp.tid()
    p = sphere_start + i
    x = point_pos_detached[n, p]
    r = point_radius[p]
    a = sphere_anchor[n, i]
    dx = wp.length(x - wp.vec3(a[0], a[1], a[2])) + ANCHOR_TOL
    lo = a[3] - dx
    hi = a[3] + dx
    s = float(0.0)
    if lo >= r:
        s = 0.0
    elif hi < 0.0:
        s = -1.0
    elif lo >= 0.0 and hi < r:
        s = 1.0
    elif box_distance(box_lo[grasp_object[n]], box_hi[grasp_object[n]], x) >= r + ANCHOR_TOL:
        s = 0.0  # outside the object's bounding box by more than the radius: sd(x) >= that distance >= r
    else:
        sd = signed_distance(mesh_ids[grasp_object[n]], x)
        sphere_anchor[n, i] = wp.vec4(x[0], x[1], x[2], sd)
        if r - sd > 0.0:
            s = wp.where(sd < 0.0, -1.0, 1.0)
    sphere_sign[n, i] = s


@wp.kernel
def _hand_in_object_terms(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    sphere_start: int,
    point_radius: wp.array(dtype=float),
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    sphere_sign: wp.array2d(dtype=float),
    term: int,
    # Data out:
    terms: wp.array2d(dtype=float),
):
    # the sign comes from the (expensive, non-differentiable) inside test of _sphere_inside;
    # only penetrating spheres query the closest point again, differentiably and without the sign
    n, i = wp.tid()
    sign = sphere_sign[n, i]
    if sign != 0.0:
        p = sphere_start + i
        depth = point_radius[p] - sign * surface_distance(mesh_ids[grasp_object[n]], point_pos[n, p])
        if depth > 0.0:
            wp.atomic_add(terms, n, term, depth)


@wp.kernel
def _self_penetration_terms(
    # Model:
    pairs: wp.array(dtype=wp.vec2i),
    point_radius: wp.array(dtype=float),
    # Data in:
    point_pos: wp.array2d(dtype=wp.vec3),
    point_pos_detached: wp.array2d(dtype=wp.vec3),
    # Data out:
    terms: wp.array2d(dtype=float),
):
    n, k = wp.tid()
    a = pairs[k][0]
    b = pairs[k][1]
    r = point_radius[a] + point_radius[b]
    dd = point_pos_detached[n, a] - point_pos_detached[n, b]
    if wp.dot(dd, dd) < r * r:  # only overlapping pairs touch the differentiable points
        diff = point_pos[n, a] - point_pos[n, b]
        v = r - wp.sqrt(wp.dot(diff, diff) + 1.0e-12)
        if v > 0.0:
            wp.atomic_add(terms, n, T_SPEN, v)


@wp.func
def _fc_contact(n: int, i: int, num_fingers: int, palm_point: int, palm_weight: float, hand_sel: wp.array2d(dtype=wp.int32),
                point_pos: wp.array2d(dtype=wp.vec3), point_normal: wp.array2d(dtype=wp.vec3)):
    """Contact ``i`` of the force-closure term: position, inward normal (scaled by its weight), weight."""
    p = palm_point
    w = palm_weight
    if i < num_fingers:
        p = hand_sel[n, i]
        w = 1.0
    return point_pos[n, p], -w * point_normal[n, p], w


@wp.kernel
def _fc_sums(
    # Model:
    num_fingers: int,
    palm_point: int,
    palm_weight: float,
    # Data in:
    hand_sel: wp.array2d(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    point_normal: wp.array2d(dtype=wp.vec3),
    # Data out:
    fc_x: wp.array(dtype=wp.vec3),  # sum of w_i x_i
    fc_f: wp.array(dtype=wp.vec3),  # sum of w_i n_i
):
    n, i = wp.tid()
    x, f, w = _fc_contact(n, i, num_fingers, palm_point, palm_weight, hand_sel, point_pos, point_normal)
    wp.atomic_add(fc_x, n, w * x)
    wp.atomic_add(fc_f, n, f)


@wp.kernel
def _fc_torques(
    # Model:
    num_fingers: int,
    palm_point: int,
    palm_weight: float,
    inv_weight: float,  # 1 / sum of the weights
    # Data in:
    hand_sel: wp.array2d(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    point_normal: wp.array2d(dtype=wp.vec3),
    fc_x: wp.array(dtype=wp.vec3),
    # Data out:
    fc_t: wp.array(dtype=wp.vec3),  # sum of w_i (x_i - c) x n_i
):
    n, i = wp.tid()
    x, f, w = _fc_contact(n, i, num_fingers, palm_point, palm_weight, hand_sel, point_pos, point_normal)
    wp.atomic_add(fc_t, n, wp.cross(x - inv_weight * fc_x[n], f))


@wp.kernel
def _fc_terms(
    # Model:
    inv_length2: float,
    # Data in:
    fc_f: wp.array(dtype=wp.vec3),
    fc_t: wp.array(dtype=wp.vec3),
    # Data out:
    terms: wp.array2d(dtype=float),
):
    n = wp.tid()
    wp.atomic_add(terms, n, T_FC, wp.dot(fc_f[n], fc_f[n]) + inv_length2 * wp.dot(fc_t[n], fc_t[n]))


@wp.kernel
def _pregrasp_q(
    # Model:
    open_pose: wp.array(dtype=float),
    close_mask: wp.array(dtype=float),  # 1 on the closing joints
    fraction: float,
    lower: wp.array(dtype=float),
    upper: wp.array(dtype=float),
    # Data in:
    q: wp.array2d(dtype=float),
    # Data out:
    q_pre: wp.array2d(dtype=float),
):
    n, j = wp.tid()
    v = q[n, j]
    q_pre[n, j] = wp.clamp(v + fraction * close_mask[j] * (open_pose[j] - v), lower[j], upper[j])


@wp.kernel(enable_backward=False)
def _touch_select(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    cand_start: wp.array(dtype=wp.int32),  # per finger, its range in cand_idx
    cand_idx: wp.array(dtype=wp.int32),  # hand point indices of the fingers' contact candidates
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    obj_sel: wp.array2d(dtype=wp.int32),
    point_pos_detached: wp.array2d(dtype=wp.vec3),
    # Data out:
    touch_sel: wp.array2d(dtype=wp.int32),  # (grasp, finger) the closest candidate's point index, -1: none
):
    n, f = wp.tid()
    best_i = int(-1)
    if obj_sel[n, f] < 0:  # a finger without a target
        best_i, _ = closest_candidate(mesh_ids[grasp_object[n]], point_pos_detached, n, cand_start[f], cand_start[f + 1], cand_idx)
    touch_sel[n, f] = best_i


@wp.kernel
def _touch_terms(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    touch_sel: wp.array2d(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    # Data out:
    terms: wp.array2d(dtype=float),
):
    n, f = wp.tid()
    p = touch_sel[n, f]
    if p >= 0:
        wp.atomic_add(terms, n, T_TOUCH, surface_distance(mesh_ids[grasp_object[n]], point_pos[n, p]))


@wp.kernel(enable_backward=False)
def _squeeze_select(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    cand_start: wp.array(dtype=wp.int32),  # per finger, its range in cand_idx
    cand_idx: wp.array(dtype=wp.int32),  # hand point indices of the fingers' contact candidates
    palm_idx: wp.array(dtype=wp.int32),  # hand point indices of the palm's auxiliary points
    num_fingers: int,
    contact: float,
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    point_pos_detached: wp.array2d(dtype=wp.vec3),
    # Data out:
    squeeze_sel: wp.array2d(dtype=wp.int32),  # (grasp, finger + palm point) touching point index, -1: not touching
):
    n, i = wp.tid()
    mesh = mesh_ids[grasp_object[n]]
    sel = int(-1)
    if i < num_fingers:
        best_i, best = closest_candidate(mesh, point_pos_detached, n, cand_start[i], cand_start[i + 1], cand_idx)
        if best < contact:
            sel = best_i
    else:
        p = palm_idx[i - num_fingers]
        if surface_distance(mesh, point_pos_detached[n, p]) < contact:
            sel = p
    squeeze_sel[n, i] = sel


@wp.kernel
def _squeeze_sums(
    # Model:
    num_fingers: int,
    # Data in:
    squeeze_sel: wp.array2d(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    point_normal: wp.array2d(dtype=wp.vec3),
    pre_point_pos: wp.array2d(dtype=wp.vec3),
    # Data out:
    sq_force: wp.array(dtype=wp.vec3),  # sum of the fingers' pushes f_i n_i
    sq_push: wp.array(dtype=float),  # sum of f_i
    sq_palm: wp.array(dtype=wp.vec3),  # sum of the touching palm points' normals (into the object)
):
    n, i = wp.tid()
    p = squeeze_sel[n, i]
    if p >= 0:
        nin = point_normal[n, p]  # the finger surface's outward normal: into the object
        if i < num_fingers:
            f = wp.max(wp.dot(point_pos[n, p] - pre_point_pos[n, p], nin), 0.0)
            wp.atomic_add(sq_force, n, f * nin)
            wp.atomic_add(sq_push, n, f)
        else:
            wp.atomic_add(sq_palm, n, nin)


@wp.kernel
def _squeeze_terms(
    # Model:
    floor: float,
    # Data in:
    sq_force: wp.array(dtype=wp.vec3),
    sq_push: wp.array(dtype=float),
    sq_palm: wp.array(dtype=wp.vec3),
    # Data out:
    terms: wp.array2d(dtype=float),
):
    n = wp.tid()
    s = sq_push[n]
    if s > 0.0:
        r = sq_force[n]
        palm = sq_palm[n]
        if wp.dot(palm, palm) > 1.0e-18:  # the palm takes any push into it
            npalm = palm / wp.sqrt(wp.dot(palm, palm))
            r = r + wp.max(-wp.dot(r, npalm), 0.0) * npalm
        wp.atomic_add(terms, n, T_SQZ, wp.sqrt(wp.dot(r, r) + 1.0e-12) / (s + floor))


@wp.kernel
def _detach_transforms(src: wp.array2d(dtype=wp.transform), dst: wp.array2d(dtype=wp.transform)):
    i, j = wp.tid()
    dst[i, j] = src[i, j]


@wp.kernel
def _detach_vec3(src: wp.array2d(dtype=wp.vec3), dst: wp.array2d(dtype=wp.vec3)):
    i, j = wp.tid()
    dst[i, j] = src[i, j]


@wp.kernel
def _total(
    # Model:
    weights: wp.array(dtype=float),
    # Data in:
    terms: wp.array2d(dtype=float),
    # Data out:
    total: wp.array(dtype=float),
):
    n = wp.tid()
    e = float(0.0)
    for t in range(wp.static(len(TERMS))):
        e += weights[t] * terms[n, t]
    total[n] = e


def geom_arrays(geoms, device) -> dict:
    """Device tables of a hand's collision primitives: link, kind, pose in the link (transform), size (vec3)."""
    pose = np.array([np.concatenate([g.pose.p, g.pose.q[1:], g.pose.q[:1]]) for g in geoms], np.float32).reshape(-1, 7)
    size = np.array([list(g.size) + [0.0] * (3 - len(g.size)) for g in geoms], np.float32).reshape(-1, 3)
    return {"link": wp.array(np.array([g.link for g in geoms], np.int32), dtype=wp.int32, device=device),
            "kind": wp.array(np.array([GEOM_KINDS[g.kind] for g in geoms], np.int32), dtype=wp.int32, device=device),
            "pose": wp.array(pose, dtype=wp.transform, device=device), "size": wp.array(size, dtype=wp.vec3, device=device)}


def palm_points(hand_model) -> np.ndarray:
    """Global point indices of the palm's auxiliary points (those on link 0): the squeeze term's reaction."""
    sl = hand_model.point_slices["aux"]
    return np.arange(sl.start, sl.stop)[hand_model.points.link[sl] == 0].astype(np.int32)


def palm_point(hand_model) -> int:
    """Global point index of the palm's contact in the force-closure term: the auxiliary point on the
    palm (link 0) nearest the centre of the palm's auxiliary points (the palmar face's middle)."""
    sl = hand_model.point_slices["aux"]
    idx = np.arange(sl.start, sl.stop)[hand_model.points.link[sl] == 0]
    if not len(idx):
        return sl.start if sl.stop > sl.start else 0
    pos = hand_model.points.pos[idx]
    return int(idx[np.argmin(np.linalg.norm(pos - pos.mean(0), axis=1))])


@dataclass
class EnergyModel:
    """Static tables for the energy: hand geometry, candidate sets, object batch, weights."""

    hand: HandArrays
    objects: object  # cordex_warp.geometry.ObjectBatch
    num_fingers: int
    geom_link: wp.array
    geom_kind: wp.array
    geom_pose: wp.array
    geom_size: wp.array
    lower: wp.array
    upper: wp.array
    pairs: wp.array
    cand_pos: wp.array  # (O, F, K) object candidates per finger
    cand_normal: wp.array
    cand_weight: wp.array  # (O, F) prior weight of each finger on each object
    cand_scale: wp.array  # (O, F) m^2: the robust prior's scale of each finger on each object (0: quadratic)
    weights: wp.array  # (len(TERMS),)
    alpha: float
    aux_start: int
    num_aux: int
    sphere_start: int
    num_spheres: int
    open_pose: wp.array = None  # (dof,) for the pre-grasp term
    close_mask: wp.array = None  # (dof,) 1 on the closing joints
    pre_fraction: float = 0.25
    use_pre: bool = False  # the pre-grasp term has a non-zero weight
    palm_point: int = 0  # global point index of the palm's contact in the force-closure term
    palm_weight: float = 1.0
    fc_length: float = 0.05  # m: torques in the force-closure term are divided by this
    touch_start: wp.array = None  # (F + 1,) per finger, its range in touch_idx (the touch term's candidates)
    touch_idx: wp.array = None  # hand point indices of the fingers' contact candidates
    use_touch: bool = False  # the touch term has a non-zero weight
    palm_idx: wp.array = None  # hand point indices of the palm's auxiliary points (the squeeze term's reaction)
    squeeze_contact: float = 0.005  # m: a finger or palm point this close to the surface takes part in the squeeze term
    squeeze_floor: float = 0.001  # m: added to the sum of the pushes in the squeeze term's denominator
    use_sqz: bool = False  # the squeeze term has a non-zero weight

    @property
    def use_pregrasp(self) -> bool:
        """The pre-grasp's kinematics are needed (by the pre or the squeeze term)."""
        return self.use_pre or self.use_sqz

    @staticmethod
    def build(hand_model, hand: HandArrays, objects, cand_pos: np.ndarray, cand_normal: np.ndarray,
              weights: dict, alpha: float, cand_weight: np.ndarray | None = None, palm_weight: float = 1.0,
              fc_length: float = 0.05, pre_fraction: float = 0.25, touch_start: np.ndarray | None = None,
              touch_idx: np.ndarray | None = None, cand_scale: np.ndarray | None = None, squeeze_contact: float = 0.005,
              squeeze_floor: float = 0.001) -> "EnergyModel":
        """``touch_start``, ``touch_idx``: the fingers' contact candidates for the touch term (finger f's are
        ``touch_idx[touch_start[f]:touch_start[f + 1]]``, global point indices); default: every contact
        candidate of each finger; the squeeze term's fingers touch by them too. ``cand_scale`` (O, F), m^2: where
        positive, that finger's prior on that object is robust (``s (1 + log(x / s))`` of its quadratic ``x`` where
        ``x > s``); default: quadratic everywhere. ``squeeze_contact``, ``squeeze_floor`` (m): the squeeze term's
        touching distance and the floor of its denominator."""
        dev = hand.device
        if touch_start is None or touch_idx is None:
            sl = hand_model.point_slices["contact"]
            touch_idx = np.concatenate([sl.start + np.nonzero(hand_model.contacts.finger == f)[0]
                                        for f in range(len(hand_model.fingers))])
            touch_start = np.concatenate([[0], np.cumsum([(hand_model.contacts.finger == f).sum()
                                                          for f in range(len(hand_model.fingers))])])
        ga = geom_arrays(hand_model.geoms, dev)
        sl_aux, sl_sph = hand.point_slices["aux"], hand.point_slices["sphere"]
        pairs = hand_model.self_collision_pairs + sl_sph.start
        return EnergyModel(
            hand=hand, objects=objects, num_fingers=len(hand_model.fingers),
            geom_link=ga["link"], geom_kind=ga["kind"], geom_pose=ga["pose"], geom_size=ga["size"],
            lower=wp.array(hand_model.lower.astype(np.float32), dtype=float, device=dev),
            upper=wp.array(hand_model.upper.astype(np.float32), dtype=float, device=dev),
            pairs=wp.array(pairs.astype(np.int32).reshape(-1, 2), dtype=wp.vec2i, device=dev),
            cand_pos=wp.array(cand_pos.astype(np.float32), dtype=wp.vec3, device=dev),
            cand_normal=wp.array(cand_normal.astype(np.float32), dtype=wp.vec3, device=dev),
            cand_weight=wp.array((np.ones(cand_pos.shape[:2]) if cand_weight is None else cand_weight).astype(np.float32),
                                 dtype=float, device=dev),
            cand_scale=wp.array((np.zeros(cand_pos.shape[:2]) if cand_scale is None else cand_scale).astype(np.float32),
                                dtype=float, device=dev),
            weights=wp.array(np.array([weights[t] for t in TERMS], np.float32), dtype=float, device=dev),
            alpha=float(alpha), aux_start=sl_aux.start, num_aux=sl_aux.stop - sl_aux.start,
            sphere_start=sl_sph.start, num_spheres=sl_sph.stop - sl_sph.start,
            palm_point=palm_point(hand_model), palm_weight=float(palm_weight), fc_length=float(fc_length),
            open_pose=wp.array(hand_model.open_pose.astype(np.float32), dtype=float, device=dev),
            close_mask=wp.array(hand_model.squeeze_joints.astype(np.float32), dtype=float, device=dev),
            pre_fraction=float(pre_fraction), use_pre=float(weights.get("pre", 0.0)) > 0.0,
            touch_start=wp.array(np.asarray(touch_start, np.int32), dtype=wp.int32, device=dev),
            touch_idx=wp.array(np.asarray(touch_idx, np.int32), dtype=wp.int32, device=dev),
            use_touch=float(weights.get("touch", 0.0)) > 0.0,
            palm_idx=wp.array(palm_points(hand_model), dtype=wp.int32, device=dev),
            squeeze_contact=float(squeeze_contact), squeeze_floor=float(squeeze_floor),
            use_sqz=float(weights.get("sqz", 0.0)) > 0.0,
        )


def _no_anchors(m: EnergyModel, n: int) -> wp.array:
    """Sphere anchors so far away that their bound decides nothing: every sphere's first inside test queries."""
    return wp.full((n, max(1, m.num_spheres)), NO_ANCHOR, dtype=wp.vec4, device=m.hand.device)


@dataclass
class EnergyData:
    """Per-batch energy state: FK state, selections, per-term values and totals."""

    fk: FKData
    grasp_object: wp.array  # (N,) int
    hand_sel: wp.array  # (N, F) global point index of each finger's hand contact point
    obj_sel: wp.array  # (N, F) object candidate index, -1 for a finger without a target
    terms: wp.array  # (N, len(TERMS))
    total: wp.array  # (N,)
    link_pose_detached: wp.array  # (N, L) copies without gradient, for cheap inside/outside tests
    point_pos_detached: wp.array  # (N, P)
    sphere_sign: wp.array  # (N, spheres): -1 inside, +1 outside, 0 clear (from the detached copy)
    sphere_anchor: wp.array  # (N, spheres) vec4: where each sphere's signed distance was last queried, and its value
    sample_hits: wp.array  # (N, samples): which primitives each object sample is inside (from the detached copy)
    geom_inv: wp.array  # (N, primitives) scratch of the inside test: world -> primitive frames (detached)
    geom_bound: wp.array  # (N, primitives) vec4: and their bounding spheres (world centre, squared radius)
    fc_x: wp.array  # (N,) force-closure sums: weighted contact positions, normals, torques
    fc_f: wp.array
    fc_t: wp.array
    pre: FKData | None = None  # the pre-grasp (shares the root pose arrays), with its own detached copies
    pre_link_detached: wp.array | None = None
    pre_point_detached: wp.array | None = None
    pre_sphere_sign: wp.array | None = None
    pre_sphere_anchor: wp.array | None = None
    pre_sample_hits: wp.array | None = None
    touch_sel: wp.array | None = None  # (N, F) the touch term's candidate per finger (point index, -1: none)
    squeeze_sel: wp.array | None = None  # (N, F + palm points) the squeeze term's touching points (-1: not touching)
    sq_force: wp.array | None = None  # (N,) the squeeze term's sums: the fingers' pushes, their magnitudes, the palm's normals
    sq_push: wp.array | None = None
    sq_palm: wp.array | None = None

    @staticmethod
    def zeros(m: EnergyModel, n: int, requires_grad: bool = True) -> "EnergyData":
        dev = m.hand.device
        fk = FKData.zeros(m.hand, n, requires_grad=requires_grad)
        pre = {}
        if m.use_pregrasp:
            p = FKData.zeros(m.hand, n, requires_grad=requires_grad)
            p.root_pos, p.root_quat = fk.root_pos, fk.root_quat  # the same pose: gradients add up there
            pre = dict(pre=p, pre_link_detached=wp.zeros((n, m.hand.num_links), dtype=wp.transform, device=dev),
                       pre_point_detached=wp.zeros((n, m.hand.num_points), dtype=wp.vec3, device=dev),
                       pre_sphere_sign=wp.zeros((n, max(1, m.num_spheres)), dtype=float, device=dev),
                       pre_sphere_anchor=_no_anchors(m, n),
                       pre_sample_hits=wp.zeros((n, m.objects.num_samples), dtype=wp.int32, device=dev))
        return EnergyData(
            fk=fk,
            grasp_object=wp.zeros(n, dtype=wp.int32, device=dev),
            hand_sel=wp.zeros((n, m.num_fingers), dtype=wp.int32, device=dev),
            obj_sel=wp.full((n, m.num_fingers), -1, dtype=wp.int32, device=dev),
            terms=wp.zeros((n, len(TERMS)), dtype=float, device=dev, requires_grad=requires_grad),
            total=wp.zeros(n, dtype=float, device=dev, requires_grad=requires_grad),
            link_pose_detached=wp.zeros((n, m.hand.num_links), dtype=wp.transform, device=dev),
            point_pos_detached=wp.zeros((n, m.hand.num_points), dtype=wp.vec3, device=dev),
            sphere_sign=wp.zeros((n, max(1, m.num_spheres)), dtype=float, device=dev),
            sphere_anchor=_no_anchors(m, n),
            sample_hits=wp.zeros((n, m.objects.num_samples), dtype=wp.int32, device=dev),
            geom_inv=wp.zeros((n, max(1, m.geom_link.shape[0])), dtype=wp.transform, device=dev),
            geom_bound=wp.zeros((n, max(1, m.geom_link.shape[0])), dtype=wp.vec4, device=dev),
            fc_x=wp.zeros(n, dtype=wp.vec3, device=dev, requires_grad=requires_grad),
            fc_f=wp.zeros(n, dtype=wp.vec3, device=dev, requires_grad=requires_grad),
            fc_t=wp.zeros(n, dtype=wp.vec3, device=dev, requires_grad=requires_grad),
            touch_sel=wp.full((n, m.num_fingers), -1, dtype=wp.int32, device=dev),
            squeeze_sel=wp.full((n, m.num_fingers + m.palm_idx.shape[0]), -1, dtype=wp.int32, device=dev),
            sq_force=wp.zeros(n, dtype=wp.vec3, device=dev, requires_grad=requires_grad),
            sq_push=wp.zeros(n, dtype=float, device=dev, requires_grad=requires_grad),
            sq_palm=wp.zeros(n, dtype=wp.vec3, device=dev, requires_grad=requires_grad),
            **pre,
        )


def energy_data(m: EnergyModel, grasp_object, root_pos, root_quat_wxyz, q, hand_sel, obj_sel,
                requires_grad: bool = True) -> EnergyData:
    """An :class:`EnergyData` filled from host arrays (root quaternions in (w, x, y, z))."""
    n = len(grasp_object)
    d = EnergyData.zeros(m, n, requires_grad=requires_grad)
    quat = np.asarray(root_quat_wxyz, np.float64).reshape(n, 4)
    d.grasp_object.assign(np.asarray(grasp_object, np.int32))
    d.fk.root_pos.assign(np.asarray(root_pos, np.float32).reshape(n, 3))
    d.fk.root_quat.assign(np.concatenate([quat[:, 1:], quat[:, :1]], axis=1).astype(np.float32))
    d.fk.q.assign(np.asarray(q, np.float32).reshape(n, -1))
    d.hand_sel.assign(np.asarray(hand_sel, np.int32))
    d.obj_sel.assign(np.asarray(obj_sel, np.int32))
    return d


def forget_anchors(d: EnergyData):
    """Forget every sphere anchor of ``d``: the next inside test queries every sphere (the cost of a first
    evaluation; the values do not change). Graph-capturable."""
    for a in (d.sphere_anchor, d.pre_sphere_anchor):
        if a is not None:
            a.fill_(NO_ANCHOR)


def energy_and_gradient(m: EnergyModel, d: EnergyData, tape, seed):
    """Energy of every grasp and its gradient (into ``d.fk.root_pos.grad``, ``root_quat.grad``,
    ``q.grad``); ``seed`` is a ones array of length N. Graph-capturable."""
    tape.reset()
    d.fk.root_pos.grad.zero_()
    d.fk.root_quat.grad.zero_()
    d.fk.q.grad.zero_()
    with tape:
        grasp_energy(m, d)
    tape.backward(grads={d.total: seed})


def _penetration(m: EnergyModel, d: EnergyData, fk: FKData, link_det, point_det, sphere_sign, sphere_anchor, hits, term: int):
    """The ``pen`` term of the hand in ``fk`` (its detached copies already written) into ``d.terms[:, term]``."""
    n, dev, o = d.fk.num_grasps, m.hand.device, m.objects
    geoms = (m.geom_link, m.geom_kind, m.geom_pose, m.geom_size, m.geom_link.shape[0], o.samples, d.grasp_object)
    # no adjoints: their inputs are detached (the frames are scratch, read only by the hit test)
    wp.launch(_geom_frames, dim=(n, m.geom_link.shape[0]), inputs=[m.geom_link, m.geom_kind, m.geom_pose, m.geom_size, link_det],
              outputs=[d.geom_inv, d.geom_bound], device=dev, record_tape=False)
    wp.launch(_object_in_hand_hits, dim=(n, o.num_samples),
              inputs=[m.geom_kind, m.geom_size, m.geom_link.shape[0], o.samples, d.grasp_object, d.geom_inv, d.geom_bound],
              outputs=[hits], device=dev, record_tape=False)
    wp.launch(_object_in_hand_terms, dim=(n, o.num_samples), inputs=[*geoms, fk.link_pose, link_det, hits, term],
              outputs=[d.terms], device=dev)
    if m.num_spheres:
        wp.launch(_sphere_inside, dim=(n, m.num_spheres),
                  inputs=[o.mesh_ids, o.box_lo, o.box_hi, m.sphere_start, m.hand.point_radius, d.grasp_object, point_det],
                  outputs=[sphere_anchor, sphere_sign], device=dev, record_tape=False)  # no adjoint: its inputs are detached
        wp.launch(_hand_in_object_terms, dim=(n, m.num_spheres),
                  inputs=[o.mesh_ids, m.sphere_start, m.hand.point_radius, d.grasp_object, fk.point_pos, sphere_sign, term],
                  outputs=[d.terms], device=dev)


def grasp_energy(m: EnergyModel, d: EnergyData):
    """FK, every energy term and the weighted total for all grasps in ``d`` (tape-differentiable)."""
    n, dev, o = d.fk.num_grasps, m.hand.device, m.objects
    d.terms.zero_()
    forward_kinematics(m.hand, d.fk)
    wp.launch(_detach_transforms, dim=d.fk.link_pose.shape, inputs=[d.fk.link_pose], outputs=[d.link_pose_detached], device=dev,
              record_tape=False)
    wp.launch(_detach_vec3, dim=d.fk.point_pos.shape, inputs=[d.fk.point_pos], outputs=[d.point_pos_detached], device=dev,
              record_tape=False)
    wp.launch(_contact_terms, dim=(n, m.num_fingers),
              inputs=[o.mesh_ids, m.cand_pos, m.cand_normal, m.cand_weight, m.cand_scale, m.alpha, d.grasp_object, d.hand_sel,
                      d.obj_sel, d.fk.point_pos, d.fk.point_normal], outputs=[d.terms], device=dev)
    if m.num_aux:
        wp.launch(_aux_terms, dim=(n, m.num_aux), inputs=[o.mesh_ids, m.aux_start, 1.0 / m.num_aux, d.grasp_object, d.fk.point_pos],
                  outputs=[d.terms], device=dev)
    wp.launch(_joint_terms, dim=(n, m.hand.dof), inputs=[m.lower, m.upper, d.fk.q], outputs=[d.terms], device=dev)
    _penetration(m, d, d.fk, d.link_pose_detached, d.point_pos_detached, d.sphere_sign, d.sphere_anchor, d.sample_hits, T_PEN)
    if m.pairs.shape[0]:
        wp.launch(_self_penetration_terms, dim=(n, m.pairs.shape[0]),
                  inputs=[m.pairs, m.hand.point_radius, d.fk.point_pos, d.point_pos_detached], outputs=[d.terms], device=dev)
    if m.use_pregrasp:
        p = d.pre
        wp.launch(_pregrasp_q, dim=(n, m.hand.dof), inputs=[m.open_pose, m.close_mask, m.pre_fraction, m.lower, m.upper, d.fk.q],
                  outputs=[p.q], device=dev)
        forward_kinematics(m.hand, p)
    if m.use_pre:  # the pre-grasp's penetration
        wp.launch(_detach_transforms, dim=p.link_pose.shape, inputs=[p.link_pose], outputs=[d.pre_link_detached], device=dev,
                  record_tape=False)
        wp.launch(_detach_vec3, dim=p.point_pos.shape, inputs=[p.point_pos], outputs=[d.pre_point_detached], device=dev,
                  record_tape=False)
        _penetration(m, d, p, d.pre_link_detached, d.pre_point_detached, d.pre_sphere_sign, d.pre_sphere_anchor, d.pre_sample_hits, T_PRE)
    if m.use_touch:  # every finger without a target by its closest candidate
        wp.launch(_touch_select, dim=(n, m.num_fingers), inputs=[o.mesh_ids, m.touch_start, m.touch_idx, d.grasp_object, d.obj_sel,
                  d.point_pos_detached], outputs=[d.touch_sel], device=dev, record_tape=False)  # no adjoint: detached
        wp.launch(_touch_terms, dim=(n, m.num_fingers), inputs=[o.mesh_ids, d.grasp_object, d.touch_sel, d.fk.point_pos],
                  outputs=[d.terms], device=dev)
    if m.use_sqz:  # the squeeze balance: the touching fingers' pushes from the pre-grasp, the palm's reaction
        ns = d.squeeze_sel.shape[1]
        wp.launch(_squeeze_select, dim=(n, ns), inputs=[o.mesh_ids, m.touch_start, m.touch_idx, m.palm_idx, m.num_fingers,
                  m.squeeze_contact, d.grasp_object, d.point_pos_detached], outputs=[d.squeeze_sel], device=dev,
                  record_tape=False)  # no adjoint: detached
        for a in (d.sq_force, d.sq_push, d.sq_palm):
            a.zero_()
        wp.launch(_squeeze_sums, dim=(n, ns), inputs=[m.num_fingers, d.squeeze_sel, d.fk.point_pos, d.fk.point_normal,
                  d.pre.point_pos], outputs=[d.sq_force, d.sq_push, d.sq_palm], device=dev)
        wp.launch(_squeeze_terms, dim=n, inputs=[m.squeeze_floor, d.sq_force, d.sq_push, d.sq_palm], outputs=[d.terms], device=dev)
    nc = m.num_fingers + 1  # the fingers and the palm
    fc = (m.num_fingers, m.palm_point, m.palm_weight)
    for a in (d.fc_x, d.fc_f, d.fc_t):
        a.zero_()
    wp.launch(_fc_sums, dim=(n, nc), inputs=[*fc, d.hand_sel, d.fk.point_pos, d.fk.point_normal], outputs=[d.fc_x, d.fc_f],
              device=dev)
    wp.launch(_fc_torques, dim=(n, nc), inputs=[*fc, 1.0 / (m.num_fingers + m.palm_weight), d.hand_sel, d.fk.point_pos,
              d.fk.point_normal, d.fc_x], outputs=[d.fc_t], device=dev)
    wp.launch(_fc_terms, dim=n, inputs=[1.0 / m.fc_length**2, d.fc_f, d.fc_t], outputs=[d.terms], device=dev)
    wp.launch(_total, dim=n, inputs=[m.weights, d.terms], outputs=[d.total], device=dev)


# ----------------------------------------------------------------------------------- metrics
@wp.kernel
def _max_object_in_hand(
    # Model:
    geom_link: wp.array(dtype=wp.int32),
    geom_kind: wp.array(dtype=wp.int32),
    geom_pose: wp.array(dtype=wp.transform),
    geom_size: wp.array(dtype=wp.vec3),
    num_geoms: int,
    samples: wp.array2d(dtype=wp.vec3),
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    link_pose: wp.array2d(dtype=wp.transform),
    # Data out:
    depth_max: wp.array(dtype=float),
):
    n, s = wp.tid()
    x = samples[grasp_object[n], s]
    for g in range(num_geoms):
        depth = geom_point_depth(link_pose[n, geom_link[g]], geom_pose[g], geom_kind[g], geom_size[g], x)
        if depth > 0.0:
            wp.atomic_max(depth_max, n, depth)


@wp.kernel
def _max_hand_in_object(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    sphere_start: int,
    point_radius: wp.array(dtype=float),
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    # Data out:
    depth_max: wp.array(dtype=float),
):
    n, i = wp.tid()
    p = sphere_start + i
    depth = point_radius[p] - signed_distance(mesh_ids[grasp_object[n]], point_pos[n, p])
    if depth > 0.0:
        wp.atomic_max(depth_max, n, depth)


@wp.kernel(enable_backward=False)
def _finger_distances(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    cand_pos: wp.array3d(dtype=wp.vec3),
    cand_start: wp.array(dtype=wp.int32),  # per finger, its range in cand_idx
    cand_idx: wp.array(dtype=wp.int32),  # hand point indices of the fingers' contact candidates
    # Data in:
    grasp_object: wp.array(dtype=wp.int32),
    hand_sel: wp.array2d(dtype=wp.int32),
    obj_sel: wp.array2d(dtype=wp.int32),
    point_pos: wp.array2d(dtype=wp.vec3),
    # Data out:
    surface: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    contact: wp.array2d(dtype=float),
):
    n, f = wp.tid()
    o = grasp_object[n]
    mesh = mesh_ids[o]
    h = point_pos[n, hand_sel[n, f]]
    q = wp.mesh_query_point_no_sign(mesh, h, MAX_QUERY)
    d = float(-1.0)
    if q.result:
        d = wp.length(h - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
    surface[n, f] = d
    k = obj_sel[n, f]
    target[n, f] = -1.0
    if k >= 0:
        target[n, f] = wp.length(h - cand_pos[o, f, k])
    _, best = closest_candidate(mesh, point_pos, n, cand_start[f], cand_start[f + 1], cand_idx)
    contact[n, f] = best


def grasp_metrics(m: EnergyModel, d: EnergyData, cand_start, cand_idx) -> dict:
    """Per grasp, after :func:`grasp_energy`: deepest interpenetration (both ways), and per finger
    the distance of its resolved hand point to the surface and to its target (-1 where none), and
    ``contact``: the distance to the surface of the closest of the finger's contact candidates
    (``cand_start``, ``cand_idx``: where the finger touches)."""
    n, dev, o = d.fk.num_grasps, m.hand.device, m.objects
    pen = wp.zeros(n, dtype=float, device=dev)
    wp.launch(_max_object_in_hand, dim=(n, o.num_samples), inputs=[m.geom_link, m.geom_kind, m.geom_pose, m.geom_size,
              m.geom_link.shape[0], o.samples, d.grasp_object, d.fk.link_pose], outputs=[pen], device=dev)
    if m.num_spheres:
        wp.launch(_max_hand_in_object, dim=(n, m.num_spheres), inputs=[o.mesh_ids, m.sphere_start, m.hand.point_radius,
                  d.grasp_object, d.fk.point_pos], outputs=[pen], device=dev)
    surface, target, contact = (wp.zeros((n, m.num_fingers), dtype=float, device=dev) for _ in range(3))
    wp.launch(_finger_distances, dim=(n, m.num_fingers), inputs=[o.mesh_ids, m.cand_pos, cand_start, cand_idx, d.grasp_object,
              d.hand_sel, d.obj_sel, d.fk.point_pos], outputs=[surface, target, contact], device=dev)
    return {"penetration": pen, "surface": surface, "target": target, "contact": contact}
