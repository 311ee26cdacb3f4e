"""Benchmark: RGB-D ray casting (cordex Renderer) against Newton's SensorCamera, same scene, same device.

    python benchmarks/bench_render.py --device cuda:0                 # 1024 views of 256x256
    python benchmarks/bench_render.py --device cpu --views 8 --size 64  # smoke test

Scene: one generated object of each category on a 3 x 3 grid (0.5 m apart), static; V cameras at
random positions, each looking at a random object. Both renderers trace every pixel against the
whole scene and write depth + colour (cordex also writes normals, part masks, instance ids and
object coordinates in the same pass). Depths are compared where both hit (Newton reports
ray distance; cordex z-depth is converted). Prints a table and the ratio; --out writes JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
from bench_common import git_commit


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None)
    ap.add_argument("--views", type=int, default=1024)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    from cordex_warp.warp_setup import init_warp

    device = init_warp(args.device)
    import newton
    import warp as wp
    from newton.sensors import SensorCamera

    from cordex_warp.objects import CATEGORIES, generate_object
    from cordex_warp.render import Renderer, ViewBatch, intrinsics_from_fov, look_at
    from cordex_warp.transforms import mat_to_quat, quat_to_mat, wxyz_to_xyzw

    assets = [generate_object(c, 0, 0) for c in CATEGORIES]
    grid = np.array([[0.5 * (i % 3 - 1), 0.5 * (i // 3 - 1), 0.0] for i in range(len(assets))])
    poses = [np.concatenate([g, [1.0, 0, 0, 0]]) for g in grid]
    rng = np.random.default_rng(0)
    V, S = args.views, args.size
    k = intrinsics_from_fov(S, S, 45.0)
    cams = []
    for _ in range(V):
        tgt = grid[rng.integers(len(grid))]
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.2
        cams.append(look_at(tgt + d / np.linalg.norm(d) * rng.uniform(0.5, 1.0), tgt))
    cams = np.stack(cams)
    views = ViewBatch(S, S, np.tile(k, (V, 1)), cams, [[(o, p) for o, p in enumerate(poses)] for _ in range(V)])

    # cordex
    r = Renderer(assets, device)
    out = r.render(views, require_visible=False)  # uploads the view tables once and allocates outputs
    times = []
    for _ in range(args.repeats):
        wp.synchronize_device(device)
        t = time.perf_counter()
        out = r.render(views, require_visible=False, out=out)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    ours_s = statistics.median(times)
    ours_depth = out["depth"].numpy()

    # Newton SensorCamera on the same scene
    b = newton.ModelBuilder()
    for a, p in zip(assets, poses):
        b.add_shape_mesh(-1, xform=wp.transform(wp.vec3(*p[:3]), wp.quat(*wxyz_to_xyzw(p[3:]))),
                         mesh=newton.Mesh(a.vertices.astype(np.float32), a.faces.astype(np.int32).reshape(-1)),
                         color=tuple(float(x) for x in a.face_colors.mean(0)))
    model = b.finalize(device=device)
    state = model.state()
    cam = SensorCamera(model)
    cam.create_default_light()
    rays = SensorCamera.compute_camera_rays_pinhole_opencv(S, S, *[float(x) for x in k], device=device)
    flip = np.diag([1.0, -1.0, -1.0])  # OpenCV (z forward, y down) -> Newton (-z forward, y up)
    tf = []
    for c in cams:
        R = quat_to_mat(c[3:]) @ flip
        tf.append(np.concatenate([c[:3], wxyz_to_xyzw(mat_to_quat(R))]))
    tfs = wp.array(np.array(tf, np.float32), dtype=wp.transformf, device=device)
    color = cam.allocate_image_color(V, S, S)
    depth = cam.allocate_image_depth(V, S, S)

    world = wp.zeros(V, dtype=wp.int32, device=device)  # every view renders the one world

    def newton_render():
        cam.update(state, tfs, rays, color_image=color, depth_image=depth, world_indices=world)

    newton_render()
    times = []
    for _ in range(args.repeats):
        wp.synchronize_device(device)
        t = time.perf_counter()
        newton_render()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    newton_s = statistics.median(times)
    nd = depth.numpy()
    ys, xs = np.mgrid[0:S, 0:S]
    ray_len = np.sqrt(((xs + 0.5 - k[2]) / k[0]) ** 2 + ((ys + 0.5 - k[3]) / k[1]) ** 2 + 1.0)
    ours_ray = ours_depth * ray_len
    both = (ours_depth > 0) & (nd > 0) & (nd < 1e3)
    err = float(np.median(np.abs(ours_ray[both] - nd[both]))) if both.any() else float("nan")
    hit_agree = float(((ours_depth > 0) == ((nd > 0) & (nd < 1e3))).mean())
    rays_total = V * S * S
    commit = git_commit()
    res = {"device": str(wp.get_device(device)), "views": V, "size": S, "commit": commit, "date": time.strftime("%Y-%m-%d"),
           "cordex_s": ours_s, "newton_s": newton_s, "cordex_rays_per_s": rays_total / ours_s, "newton_rays_per_s": rays_total / newton_s,
           "cordex_images_per_s": V / ours_s, "newton_images_per_s": V / newton_s, "speedup": newton_s / ours_s,
           "median_depth_diff_m": err, "hit_mask_agreement": hit_agree}
    print(f"\ndevice {res['device']}, {V} views of {S}x{S}, 9 objects, commit {commit}")
    print(f"{'renderer':10s} {'ms':>9s} {'Grays/s':>9s} {'images/s':>10s}")
    print(f"{'cordex':10s} {ours_s * 1e3:9.2f} {res['cordex_rays_per_s'] / 1e9:9.3f} {res['cordex_images_per_s']:10.0f}")
    print(f"{'newton':10s} {newton_s * 1e3:9.2f} {res['newton_rays_per_s'] / 1e9:9.3f} {res['newton_images_per_s']:10.0f}")
    print(f"speedup cordex/newton {res['speedup']:.2f}x; median |depth diff| {err:.2e} m; hit masks agree on {100 * hit_agree:.2f}% of pixels")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
