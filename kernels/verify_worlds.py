"""Per-world object queries of the verification stage: worlds that each hold one of several objects.

The closest approach of groups of hand collision primitives (one group per finger, and the whole
hand) to sets of object surface samples (functional region, avoidance region, whole surface), and
the deepest point of the hand inside the object, with the object of each world looked up (one
object in every world gives the same bits as the single-object queries these replaced): ``world_object[w]``
indexes the objects' sample ranges (``sample_start``: object ``o``'s samples are
``sample_start[o]:sample_start[o + 1]`` of the concatenated sample arrays) and their meshes
(``mesh_ids``). Only the verification stage uses these. All poses are Newton body transforms
(``wp.transform``: position, quaternion xyzw).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .losses import signed_distance
from .proximity import BIG, CORE_POINTS, primitive_core_point, primitive_signed_distance


@wp.kernel
def _world_region_proximity(
    # Model:
    geom_body: wp.array(dtype=wp.int32),  # body index within a world
    geom_kind: wp.array(dtype=wp.int32),
    geom_pose: wp.array(dtype=wp.transform),  # in the body frame
    geom_size: wp.array(dtype=wp.vec3),
    geom_group: wp.array(dtype=wp.int32),  # finger group of the geom, -1 for none
    num_groups: int,  # finger groups; group num_groups is the whole hand
    sample_pos: wp.array(dtype=wp.vec3),  # object frame, every object's samples one after the other
    sample_set: wp.array(dtype=wp.int32),  # which sample set each sample belongs to
    sample_start: wp.array(dtype=wp.int32),  # (objects + 1,) first sample of each object
    world_object: wp.array(dtype=wp.int32),  # (world,) the object of each world
    bodies_per_world: int,
    object_body: int,  # body index of the object within a world
    # Data in:
    body_q: wp.array(dtype=wp.transform),
    # Data out:
    dist: wp.array3d(dtype=float),  # (world, set, group + 1), initialised to BIG
):
    w, j = wp.tid()
    o = world_object[w]
    s = sample_start[o] + j
    if s >= sample_start[o + 1]:
        return
    base = w * bodies_per_world
    x = wp.transform_point(body_q[base + object_body], sample_pos[s])
    k = sample_set[s]
    for g in range(geom_body.shape[0]):
        X = wp.transform_multiply(body_q[base + geom_body[g]], geom_pose[g])
        d = primitive_signed_distance(geom_kind[g], geom_size[g], wp.transform_point(wp.transform_inverse(X), x))
        wp.atomic_min(dist, w, k, num_groups, d)
        if geom_group[g] >= 0:
            wp.atomic_min(dist, w, k, geom_group[g], d)


def world_region_proximity(geoms: dict, samples: dict, world_object, bodies_per_world: int, object_body: int, body_q,
                           num_sets: int):
    """(world, set, group) closest signed distance between hand groups and the sample sets of each
    world's object (min over samples, so the order of the atomics does not matter: the same on
    every device).

    ``geoms``: dict of device arrays body/kind/pose/size/group and ``num_groups``; ``samples``:
    dict of device arrays pos/set/start and ``max_count`` (the most samples of one object);
    ``world_object``: (world,) int32 device array. The last group index is the whole hand."""
    dev = body_q.device
    num_worlds = world_object.shape[0]
    dist = wp.full((num_worlds, num_sets, geoms["num_groups"] + 1), BIG, dtype=float, device=dev)
    wp.launch(_world_region_proximity, dim=(num_worlds, samples["max_count"]),
              inputs=[geoms["body"], geoms["kind"], geoms["pose"], geoms["size"], geoms["group"], geoms["num_groups"],
                      samples["pos"], samples["set"], samples["start"], world_object, bodies_per_world, object_body, body_q],
              outputs=[dist], device=dev)
    return dist


@wp.kernel
def _world_group_hand_in_object_depth(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),  # (objects,) each object's mesh (object frame)
    world_object: wp.array(dtype=wp.int32),  # (world,) the object of each world
    geom_body: wp.array(dtype=wp.int32),  # body index within a world
    geom_kind: wp.array(dtype=wp.int32),
    geom_pose: wp.array(dtype=wp.transform),  # in the body frame
    geom_size: wp.array(dtype=wp.vec3),
    geom_group: wp.array(dtype=wp.int32),  # group of the geom, -1 for none
    bodies_per_world: int,
    object_body: int,
    # Data in:
    body_q: wp.array(dtype=wp.transform),
    # Data out:
    depth: wp.array2d(dtype=float),  # (world, group), initialised to 0
):
    w, g, k = wp.tid()
    grp = geom_group[g]
    if grp < 0:
        return
    base = w * bodies_per_world
    p, r = primitive_core_point(geom_kind[g], geom_size[g], k)
    x = wp.transform_point(wp.transform_multiply(body_q[base + geom_body[g]], geom_pose[g]), p)
    xo = wp.transform_point(wp.transform_inverse(body_q[base + object_body]), x)
    wp.atomic_max(depth, w, grp, r - signed_distance(mesh_ids[world_object[w]], xo))


def world_hand_in_object_depth(mesh_ids, world_object, geoms: dict, bodies_per_world: int, object_body: int, body_q):
    """(world,) deepest point of the hand's primitives inside each world's object (0 if none):
    over each primitive's core points (:func:`.proximity.primitive_core_point`), its radius minus the
    signed distance (ray-cast parity sign) of the core point to the world's object mesh (every primitive in
    one group of :func:`world_group_depth`'s kernel)."""
    dev = body_q.device
    num_worlds = world_object.shape[0]
    n = geoms["body"].shape[0]
    depth = wp.zeros((num_worlds, 1), dtype=float, device=dev)
    wp.launch(_world_group_hand_in_object_depth, dim=(num_worlds, n, CORE_POINTS),
              inputs=[mesh_ids, world_object, geoms["body"], geoms["kind"], geoms["pose"], geoms["size"],
                      wp.zeros(n, dtype=wp.int32, device=dev), bodies_per_world, object_body, body_q], outputs=[depth], device=dev)
    return depth.flatten()


def world_group_depth(mesh_ids, geoms: dict, samples: dict, world_object, bodies_per_world: int, object_body: int, body_q,
                      surface_set: int):
    """(world, group) deepest interpenetration, both ways, of each group of hand primitives (``geoms["group"]``,
    ``geoms["num_groups"]`` groups; -1: in none) with each world's object (0 if none): the deepest
    object surface sample (set ``surface_set``) inside one of the group's primitives, and the deepest
    core point of one of them inside the object mesh (as :func:`world_hand_in_object_depth`, per group)."""
    dev = body_q.device
    num_worlds = world_object.shape[0]
    G = geoms["num_groups"]
    inside = world_region_proximity(geoms, samples, world_object, bodies_per_world, object_body, body_q, surface_set + 1)
    depth = wp.zeros((num_worlds, max(G, 1)), dtype=float, device=dev)
    wp.launch(_world_group_hand_in_object_depth, dim=(num_worlds, geoms["body"].shape[0], CORE_POINTS),
              inputs=[mesh_ids, world_object, geoms["body"], geoms["kind"], geoms["pose"], geoms["size"], geoms["group"],
                      bodies_per_world, object_body, body_q], outputs=[depth], device=dev)
    return np.maximum(np.maximum(-inside.numpy()[:, surface_set, :G], depth.numpy()[:, :G]), 0.0)


@wp.kernel(enable_backward=False)
def _accumulate_overflow(
    # Model:
    mask: int,  # the bits that count (capacity overflows)
    contact_max: int,  # the collision pipeline's contact capacity (all worlds)
    full_bit: int,  # the bit that says the collision pipeline's buffer filled up
    # Data in:
    step_overflow: wp.array(dtype=wp.int32),  # (world,) the solver's overflow bits of the latest step
    contact_count: wp.array(dtype=wp.int32),  # (1,) contacts the collision pipeline wrote
    # Data out:
    overflow: wp.array(dtype=wp.int32),  # (world,) every bit seen since it was zeroed
):
    w = wp.tid()
    bits = step_overflow[w] & mask
    if contact_count[0] >= contact_max:  # some of its writers stop counting at the capacity: full may mean dropped
        bits = bits | full_bit
    overflow[w] = overflow[w] | bits


def accumulate_overflow(mask: int, step_overflow, overflow, contact_count, contact_max: int, full_bit: int):
    """OR the ``mask`` bits of one step's per-world overflow bitmask (the solver's ``OVERFLOW`` observable)
    into ``overflow``, so that a batch's whole run can be read once at its end (graph-capturable), and
    ``full_bit`` in every world once ``contact_count`` (a collision pipeline's, all worlds) reaches
    ``contact_max``."""
    wp.launch(_accumulate_overflow, dim=overflow.shape[0], inputs=[mask, contact_max, full_bit, step_overflow, contact_count],
              outputs=[overflow], device=overflow.device)
