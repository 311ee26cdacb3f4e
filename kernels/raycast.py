"""Batched RGB-D ray casting against wp.Mesh BVHs: one thread per (view, pixel).

Camera convention (OpenCV): pinhole with intrinsics (fx, fy, cx, cy) in pixels; camera frame
x right, y down, z forward; ``cam_pose[v]`` maps camera to world. Pixel (x, y) has its centre at
(x + 0.5, y + 0.5). The ray of a pixel is ``((x + 0.5 - cx) / fx, (y + 0.5 - cy) / fy, 1)`` in the
camera frame, so the ray parameter of a hit *is* its metric z-depth.

Each view sees the instances ``view_inst_start[v] .. view_inst_start[v + 1]`` (a mesh and an
object-to-world pose each). Outputs per pixel: z-depth (0 where nothing is hit), RGB (face colour,
Lambert + ambient under the view's light, or the view's background), surface normal in the
camera frame, a part mask (0 background, 1 object, 2 functional region, 3 avoidance region), the
instance hit (-1 for none) and the hit point in the object's frame.
"""

from __future__ import annotations

import warp as wp

MASK_BACKGROUND, MASK_OBJECT, MASK_FUNCTIONAL, MASK_AVOID = 0, 1, 2, 3


@wp.kernel
def _raycast(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    face_offset: wp.array(dtype=wp.int32),
    face_color: wp.array(dtype=wp.vec3),
    face_label: wp.array(dtype=wp.int32),
    mesh_bound: wp.array(dtype=wp.vec4),
    inst_mesh: wp.array(dtype=wp.int32),
    inst_pose: wp.array(dtype=wp.transform),
    view_inst_start: wp.array(dtype=wp.int32),
    cam_pose: wp.array(dtype=wp.transform),
    intrinsics: wp.array(dtype=wp.vec4),
    light_dir: wp.array(dtype=wp.vec3),
    ambient: wp.array(dtype=float),
    bg_color: wp.array(dtype=wp.vec3),
    bg_noise: wp.array(dtype=float),
    seed: int,
    max_depth: float,
    # Data out:
    depth: wp.array3d(dtype=float),
    rgb: wp.array3d(dtype=wp.vec3),
    normal: wp.array3d(dtype=wp.vec3),
    mask: wp.array3d(dtype=wp.int32),
    instance: wp.array3d(dtype=wp.int32),
    obj_coords: wp.array3d(dtype=wp.vec3),
):
    v, y, x = wp.tid()
    k = intrinsics[v]
    d_cam = wp.vec3((float(x) + 0.5 - k[2]) / k[0], (float(y) + 0.5 - k[3]) / k[1], 1.0)
    X = cam_pose[v]
    o_w = wp.transform_get_translation(X)
    d_w = wp.transform_vector(X, d_cam)
    best_t = max_depth
    best_i = int(-1)
    best_face = int(-1)
    best_n = wp.vec3(0.0)
    best_p = wp.vec3(0.0)
    for i in range(view_inst_start[v], view_inst_start[v + 1]):
        P = inst_pose[i]
        inv = wp.transform_inverse(P)
        lo = wp.transform_point(inv, o_w)
        ld = wp.transform_vector(inv, d_w)
        # skip the BVH when the ray misses the mesh's bounding sphere (or only behind the best hit)
        bs = mesh_bound[inst_mesh[i]]
        oc = lo - wp.vec3(bs[0], bs[1], bs[2])
        a2 = wp.dot(ld, ld)
        b2 = wp.dot(oc, ld)
        disc = b2 * b2 - a2 * (wp.dot(oc, oc) - bs[3] * bs[3])
        if disc < 0.0:
            continue
        if (-b2 - wp.sqrt(disc)) / a2 > best_t:
            continue
        q = wp.mesh_query_ray(mesh_ids[inst_mesh[i]], lo, ld, best_t)
        if q.result:
            if q.t < best_t:
                best_t = q.t
                best_i = i
                best_face = q.face
                best_n = wp.transform_vector(P, q.normal)
                best_p = lo + q.t * ld
    if best_i >= 0:
        m = inst_mesh[best_i]
        f = face_offset[m] + best_face
        n_w = wp.normalize(best_n)
        if wp.dot(n_w, d_w) > 0.0:  # seen from behind (should not happen on closed outward meshes)
            n_w = -n_w
        shade = ambient[v] + (1.0 - ambient[v]) * wp.max(wp.dot(n_w, light_dir[v]), 0.0)
        depth[v, y, x] = best_t
        rgb[v, y, x] = face_color[f] * shade
        normal[v, y, x] = wp.quat_rotate_inv(wp.transform_get_rotation(X), n_w)
        mask[v, y, x] = MASK_OBJECT + face_label[f]
        instance[v, y, x] = best_i
        obj_coords[v, y, x] = best_p
    else:
        a = bg_noise[v]
        c = bg_color[v]
        if a > 0.0:
            state = wp.rand_init(seed, (v * depth.shape[1] + y) * depth.shape[2] + x)
            c = c + a * wp.vec3(wp.randf(state) - 0.5, wp.randf(state) - 0.5, wp.randf(state) - 0.5)
        depth[v, y, x] = 0.0
        rgb[v, y, x] = wp.vec3(wp.clamp(c[0], 0.0, 1.0), wp.clamp(c[1], 0.0, 1.0), wp.clamp(c[2], 0.0, 1.0))
        normal[v, y, x] = wp.vec3(0.0)
        mask[v, y, x] = MASK_BACKGROUND
        instance[v, y, x] = -1
        obj_coords[v, y, x] = wp.vec3(0.0)


@wp.kernel
def _depth_noise(
    # Model:
    intrinsics: wp.array(dtype=wp.vec4),
    sigma0: float, sigma_z2: float, baseline: float, subpixel: float,
    grazing_cos: float, edge_jump: float, edge_drop: float, missing: float, seed: int,
    # Data in:
    depth: wp.array3d(dtype=float),
    normal: wp.array3d(dtype=wp.vec3),
    # Data out:
    noisy: wp.array3d(dtype=float),
):
    """Stereo/ToF-like noise: dropout at grazing angles, at depth edges and at random; Gaussian
    noise growing with z^2; disparity quantisation (subpixel steps for a given baseline)."""
    v, y, x = wp.tid()
    z = depth[v, y, x]
    H = depth.shape[1]
    W = depth.shape[2]
    out = float(0.0)
    if z > 0.0:
        state = wp.rand_init(seed, (v * H + y) * W + x)
        k = intrinsics[v]
        ray = wp.normalize(wp.vec3((float(x) + 0.5 - k[2]) / k[0], (float(y) + 0.5 - k[3]) / k[1], 1.0))
        keep = wp.abs(wp.dot(ray, normal[v, y, x])) >= grazing_cos
        edge = False
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                yy = wp.clamp(y + dy, 0, H - 1)
                xx = wp.clamp(x + dx, 0, W - 1)
                zn = depth[v, yy, xx]
                if zn <= 0.0 or wp.abs(zn - z) > edge_jump:
                    edge = True
        if edge and wp.randf(state) < edge_drop:
            keep = False
        if wp.randf(state) < missing:
            keep = False
        if keep:
            zz = z + (sigma0 + sigma_z2 * z * z) * wp.randn(state)
            if subpixel > 0.0 and baseline > 0.0 and zz > 0.0:
                disparity = k[0] * baseline / zz
                disparity = wp.round(disparity * subpixel) / subpixel
                if disparity > 0.0:
                    zz = k[0] * baseline / disparity
                else:
                    zz = 0.0
            out = wp.max(zz, 0.0)
    noisy[v, y, x] = out


@wp.kernel
def _backproject(
    # Model:
    cam_pose: wp.array(dtype=wp.transform),
    intrinsics: wp.array(dtype=wp.vec4),
    # Data in:
    depth: wp.array3d(dtype=float),
    # Data out:
    points_cam: wp.array3d(dtype=wp.vec3),
    points_world: wp.array3d(dtype=wp.vec3),
):
    v, y, x = wp.tid()
    z = depth[v, y, x]
    k = intrinsics[v]
    p = z * wp.vec3((float(x) + 0.5 - k[2]) / k[0], (float(y) + 0.5 - k[3]) / k[1], 1.0)
    points_cam[v, y, x] = p
    if z > 0.0:
        points_world[v, y, x] = wp.transform_point(cam_pose[v], p)
    else:
        points_world[v, y, x] = wp.vec3(0.0)


@wp.kernel
def _sample_valid(
    # Model:
    seed: int, tries: int,
    # Data in:
    depth: wp.array3d(dtype=float),
    pixel_mask: wp.array3d(dtype=wp.int32),
    min_mask: int,
    # Data out:
    index: wp.array2d(dtype=wp.int32),
):
    """For each view, ``index.shape[1]`` random pixels with depth > 0 and mask >= min_mask
    (rejection sampling, ``tries`` attempts each; -1 where none was found)."""
    v, s = wp.tid()
    H = depth.shape[1]
    W = depth.shape[2]
    state = wp.rand_init(seed, v * index.shape[1] + s)
    found = int(-1)
    for _t in range(tries):
        p = wp.randi(state, 0, H * W)
        y = p // W
        x = p - y * W
        if found < 0 and depth[v, y, x] > 0.0 and pixel_mask[v, y, x] >= min_mask:
            found = p
    index[v, s] = found


# ----------------------------------------------------------------------------------- farthest-point sampling
@wp.kernel
def _fps_init(
    # Data in:
    depth: wp.array3d(dtype=float),
    pixel_mask: wp.array3d(dtype=wp.int32),
    min_mask: int,
    start: wp.array2d(dtype=wp.int32),  # (V, >=1): the first sample of each view (a valid pixel or -1)
    # Data out:
    dist: wp.array2d(dtype=float),  # (V, H*W): squared distance to the chosen set; -1 for invalid pixels
    last: wp.array(dtype=wp.int32),
):
    v, y, x = wp.tid()
    W = depth.shape[2]
    ok = depth[v, y, x] > 0.0 and pixel_mask[v, y, x] >= min_mask
    dist[v, y * W + x] = wp.where(ok, 1.0e30, -1.0)
    if y == 0 and x == 0:
        last[v] = start[v, 0]


@wp.kernel
def _fps_update(
    # Data in:
    points: wp.array2d(dtype=wp.vec3),  # (V, H*W)
    last: wp.array(dtype=wp.int32),
    # Data out:
    dist: wp.array2d(dtype=float),
    best: wp.array(dtype=float),
):
    v, p = wp.tid()
    l = last[v]
    if l >= 0 and dist[v, p] >= 0.0:
        e = points[v, p] - points[v, l]
        nd = wp.min(dist[v, p], wp.dot(e, e))
        dist[v, p] = nd
        wp.atomic_max(best, v, nd)


@wp.kernel
def _fps_pick(
    # Data in:
    dist: wp.array2d(dtype=float),
    best: wp.array(dtype=float),
    # Data out:
    pick: wp.array(dtype=wp.int32),
):
    v, p = wp.tid()
    if best[v] >= 0.0 and dist[v, p] == best[v]:
        wp.atomic_min(pick, v, p)  # ties: the smallest pixel index, as numpy.argmax


@wp.kernel
def _fps_store(
    k: int,
    # Data out:
    pick: wp.array(dtype=wp.int32),
    best: wp.array(dtype=float),
    last: wp.array(dtype=wp.int32),
    index: wp.array2d(dtype=wp.int32),
):
    v = wp.tid()
    c = pick[v]
    if c == 2147483647:
        c = -1
    if k == 0:
        c = last[v]
    index[v, k] = c
    last[v] = c
    pick[v] = 2147483647
    best[v] = -1.0


def farthest_pixels(points, depth, pixel_mask, min_mask: int, start, count: int, index):
    """Farthest-point sampling over each view's valid pixels, on device: ``index`` (V, count) pixel
    indices (row-major), starting from ``start[:, 0]``; -1 where a view has no valid pixel."""
    V, H, W = depth.shape
    dev = depth.device
    pts = points.reshape((V, H * W))
    dist = wp.empty((V, H * W), dtype=float, device=dev)
    last = wp.empty(V, dtype=wp.int32, device=dev)
    best = wp.full(V, -1.0, dtype=float, device=dev)
    pick = wp.full(V, 2147483647, dtype=wp.int32, device=dev)
    wp.launch(_fps_init, dim=(V, H, W), inputs=[depth, pixel_mask, int(min_mask), start], outputs=[dist, last], device=dev)
    wp.launch(_fps_store, dim=V, inputs=[0], outputs=[pick, best, last, index], device=dev)
    for k in range(1, count):
        wp.launch(_fps_update, dim=(V, H * W), inputs=[pts, last], outputs=[dist, best], device=dev)
        wp.launch(_fps_pick, dim=(V, H * W), inputs=[dist, best], outputs=[pick], device=dev)
        wp.launch(_fps_store, dim=V, inputs=[k], outputs=[pick, best, last, index], device=dev)


# ----------------------------------------------------------------------------------- rays through an object
EXIT_EPS = 1e-5  # m: how far past the entry point the second query starts (skips the entry triangle and its edge twins)


@wp.kernel(enable_backward=False)
def _exit_points(
    # Model:
    mesh_ids: wp.array(dtype=wp.uint64),
    max_t: float,
    # Data in:
    ray_mesh: wp.array(dtype=wp.int32),
    origin: wp.array(dtype=wp.vec3),
    direction: wp.array(dtype=wp.vec3),
    # Data out:
    point: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
    found: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    m = mesh_ids[ray_mesh[i]]
    d = wp.normalize(direction[i])
    found[i] = 0
    q = wp.mesh_query_ray(m, origin[i], d, max_t)
    if q.result:
        s = origin[i] + (q.t + EXIT_EPS) * d
        q2 = wp.mesh_query_ray(m, s, d, max_t)
        if q2.result:
            point[i] = s + q2.t * d
            normal[i] = wp.normalize(q2.normal)
            found[i] = 1


def exit_points(mesh_ids, ray_mesh, origin, direction, point, normal, found, max_t: float = 1.0e3):
    """Per ray, the second surface crossing along ``direction`` from ``origin`` (where a ray that enters a
    closed mesh leaves it): ``point``, the crossed face's unit normal (outward on a consistently wound mesh)
    and ``found`` 1, or ``found`` 0 where the ray crosses the surface fewer than twice within ``max_t``."""
    wp.launch(_exit_points, dim=len(origin), inputs=[mesh_ids, float(max_t), ray_mesh, origin, direction],
              outputs=[point, normal, found], device=origin.device)
