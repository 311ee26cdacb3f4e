"""Render: ray-cast depth against analytic shapes and trimesh, masks, back-projection, noise, datasets."""

import json
import os

import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

from cordex_warp.errors import CordexError
from cordex_warp.objects import generate_object
from cordex_warp.objects.asset import ObjectAsset
from cordex_warp.render import (
    DepthNoise,
    RenderConfig,
    RenderDataset,
    Renderer,
    ViewBatch,
    intrinsics_from_fov,
    look_at,
    project,
    render_dataset,
    sphere_views,
)
from cordex_warp.scenes.object_usd import write_object_usd
from cordex_warp.transforms import quat_to_mat

W, H = 96, 72


def asset_of(mesh, name="shape", functional=None):
    f = np.asarray(functional if functional is not None else [0])
    a = ObjectAsset(name, "test", np.asarray(mesh.vertices, float), np.asarray(mesh.faces), np.full((len(mesh.faces), 3), 0.7),
                    {"functional_x": f}, [np.asarray(mesh.vertices)], ("index",))
    return a.compute_mass_properties(500.0)


def rays(vb, v):
    k, cp = vb.intrinsics[v], vb.cam_pose[v]
    R = quat_to_mat(cp[3:])
    ys, xs = np.mgrid[0:vb.height, 0:vb.width]
    dc = np.stack([(xs + 0.5 - k[2]) / k[0], (ys + 0.5 - k[3]) / k[1], np.ones(xs.shape)], -1).reshape(-1, 3)
    return cp[:3], dc @ R.T, R


def edge_pixels(hit: np.ndarray) -> np.ndarray:
    """Pixels next to a change of the hit mask (silhouette), shape (H, W)."""
    h = hit.astype(int)
    e = np.zeros_like(hit)
    e[1:] |= h[1:] != h[:-1]
    e[:-1] |= h[1:] != h[:-1]
    e[:, 1:] |= h[:, 1:] != h[:, :-1]
    e[:, :-1] |= h[:, 1:] != h[:, :-1]
    return e


def views_of(eyes, target=(0, 0, 0), pose=(0, 0, 0, 1.0, 0, 0, 0)):
    k = np.tile(intrinsics_from_fov(W, H, 50.0), (len(eyes), 1))
    return ViewBatch(W, H, k, np.stack([look_at(e, target) for e in eyes]), [[(0, np.array(pose, float))] for _ in eyes])


def test_box_depth_is_analytic(device):
    half = np.array([0.1, 0.05, 0.15])
    a = asset_of(trimesh.creation.box(2 * half))
    vb = views_of([[1.0, 0.2, 0.3], [-0.4, -0.8, 0.5], [0.0, 0.01, -1.0]])
    out = Renderer([a], device).render(vb)
    depth = out["depth"].numpy()
    for v in range(len(vb)):
        o, d, R = rays(vb, v)
        with np.errstate(divide="ignore", invalid="ignore"):  # slab method
            t1, t2 = (-half - o) / d, (half - o) / d
        tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
        hit = (tn <= tf) & (tf > 0)
        z = np.where(hit, tn, 0.0)  # d has unit camera-z, so t is z-depth
        ours = depth[v].reshape(-1)
        both = hit & (ours > 0)
        assert np.abs(ours[both] - z[both]).max() < 1e-5
        mismatch = (hit != (ours > 0)).reshape(H, W)
        assert not (mismatch & ~edge_pixels(hit.reshape(H, W))).any()


def test_sphere_depth_matches_analytic_within_tessellation(device):
    r = 0.1
    a = asset_of(trimesh.creation.icosphere(subdivisions=5, radius=r))
    vb = views_of([[0.5, 0.1, 0.2], [0.0, -0.45, -0.2]])
    depth = Renderer([a], device).render(vb)["depth"].numpy()
    for v in range(len(vb)):
        o, d, _ = rays(vb, v)
        b, c = (d * o).sum(1), (o @ o) - r * r
        aa = (d * d).sum(1)
        disc = b * b - aa * c
        hit = disc > 0
        z = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / aa, 0.0)
        ours = depth[v].reshape(-1)
        both = hit & (ours > 0) & ~edge_pixels(hit.reshape(H, W)).reshape(-1)  # off the silhouette: the
        assert both.sum() > 500  # mesh's polygonal outline lies inside the true circle there
        assert np.abs(ours[both] - z[both]).max() < 1e-4
        mismatch = (hit != (ours > 0)).reshape(H, W)
        assert not (mismatch & ~edge_pixels(hit.reshape(H, W))).any()


@pytest.mark.parametrize("category", ["drill", "spray_bottle", "syringe"])
def test_depth_and_part_masks_match_trimesh_on_generated_objects(category, device):
    a = generate_object(category, 0, 1)
    vb = sphere_views(0, 0.45, 3, W, H, 45.0, np.random.default_rng(0))
    out = Renderer([a], device).render(vb)
    depth, mask, normal = out["depth"].numpy(), out["mask"].numpy(), out["normal"].numpy()
    caster = RayMeshIntersector(a.trimesh())
    label = np.ones(len(a.faces), int)
    label[a.region_mask("functional")] = 2
    label[a.region_mask("avoid")] = 3
    for v in range(len(vb)):
        o, d, R = rays(vb, v)
        loc, ri, tri = caster.intersects_location(np.tile(o, (len(d), 1)), d, multiple_hits=False)
        z = np.zeros(len(d))
        z[ri] = ((loc - o) @ R)[:, 2]
        lab = np.zeros(len(d), int)
        lab[ri] = label[tri]
        ours = depth[v].reshape(-1)
        both = (z > 0) & (ours > 0)
        assert np.abs(ours[both] - z[both]).max() < 1e-4
        hit = (z > 0).reshape(H, W)
        assert not ((hit != (ours > 0).reshape(H, W)) & ~edge_pixels(hit)).any()
        agree = mask[v].reshape(-1)[both] == lab[both]
        assert agree.mean() > 0.995
        # normals are unit, in the camera frame, facing the camera
        n = normal[v].reshape(-1, 3)[both]
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-4)
        assert np.all((n * (d[both] @ R)).sum(1) < 0)
    seen = set(np.unique(mask).tolist())
    assert 2 in seen  # the functional region is visible somewhere
    assert 3 in seen or category == "syringe"  # (a 0.4 mm needle covers no pixel centre at this size)


def _coverage(points, samples):
    """Largest distance from a point to its nearest sample."""
    return np.sqrt(((points[:, None] - samples[None]) ** 2).sum(-1).min(1)).max()


def test_backprojection_reprojects_and_lies_on_the_surface(device):
    a = generate_object("hammer", 0, 0)
    vb = sphere_views(0, 0.6, 2, W, H, 45.0)
    r = Renderer([a], device)
    out = r.render(vb)
    pc, pw = r.backproject(out)
    pc, pw, depth = pc.numpy(), pw.numpy(), out["depth"].numpy()
    ys, xs = np.mgrid[0:H, 0:W]
    for v in range(2):
        valid = depth[v] > 0
        uv = project(pc[v][valid], vb.intrinsics[v])
        np.testing.assert_allclose(uv, np.stack([xs[valid] + 0.5, ys[valid] + 0.5], -1), atol=1e-3)
        _, dist, _ = trimesh.proximity.closest_point(a.trimesh(), pw[v][valid][::7])
        assert dist.max() < 1e-5
        # obj_coords are the same points in the object's frame (here the object frame is the world)
        np.testing.assert_allclose(out["obj_coords"].numpy()[v][valid], pw[v][valid], atol=1e-5)
    pts = r.sample_points(out, 256, seed=3, frame="world")
    assert pts.shape == (2, 256, 3) and not np.isnan(pts).any()
    # farthest-point sampling on device: the same picks as the host reference from the same start
    from cordex_warp.geometry import farthest_point_sampling

    fps = r.sample_points(out, 64, seed=3, frame="world", method="fps")
    for v in range(2):
        valid = pw[v][depth[v] > 0].astype(np.float32)
        start = int(np.nonzero(np.all(valid == fps[v, 0].astype(np.float32), axis=1))[0][0])
        host = valid[farthest_point_sampling(valid, 64, start)]
        same = (np.linalg.norm(host[:, None] - fps[v][None], axis=-1) < 1e-6).any(1).mean()
        assert same > 0.9, same
        # coverage: every valid point is close to the sample set, as close as the host's picks make it
        assert _coverage(valid, fps[v]) <= _coverage(valid, host) * 1.05 + 1e-6


def test_noise_model(device):
    a = generate_object("aerosol_can", 0, 0)
    vb = sphere_views(0, 0.5, 2, W, H, 45.0)
    r = Renderer([a], device)
    clean = r.render(vb)
    np.testing.assert_array_equal(clean["depth"].numpy(), clean["depth_clean"].numpy())
    noisy1 = r.render(vb, DepthNoise.preset("stereo"), seed=4)
    noisy2 = r.render(vb, DepthNoise.preset("stereo"), seed=4)
    d0, d1 = clean["depth"].numpy(), noisy1["depth"].numpy()
    # deterministic for a seed, on a GPU too: per-pixel noise, and the ray cast's atomics are min/max (order-free)
    np.testing.assert_array_equal(d1, noisy2["depth"].numpy())
    assert np.all(d1[d0 == 0] == 0)  # no depth appears from nothing
    valid = d1 > 0
    assert 0.5 < valid.sum() / (d0 > 0).sum() < 1.0  # edges / grazing angles drop pixels
    err = np.abs(d1 - d0)[valid]
    assert 1e-4 < np.median(err) < 5e-3
    tof = r.render(vb, DepthNoise.preset("tof"), seed=4)["depth"].numpy()
    assert not np.array_equal(tof, d1)
    with pytest.raises(CordexError, match="none, stereo or tof"):
        DepthNoise.preset("lidar")


def test_zero_copy_torch_view(device):
    import torch
    import warp as wp

    if wp.get_device(device).is_cuda and not torch.cuda.is_available():
        pytest.skip("this PyTorch has no CUDA: no zero-copy view of a GPU array")
    a = generate_object("pipette", 0, 0)
    out = Renderer([a], device).render(sphere_views(0, 0.4, 1, 32, 24, 45.0))
    t = wp.to_torch(out["depth"])
    assert t.shape == (1, 24, 32)
    t[0, 0, 0] = 123.0  # same memory
    if t.is_cuda:  # the write runs on PyTorch's stream, the read back on Warp's
        torch.cuda.synchronize()
    assert out["depth"].numpy()[0, 0, 0] == 123.0


def test_render_bad_inputs(device):
    a = generate_object("drill", 0, 0)
    r = Renderer([a], device)
    with pytest.raises(CordexError, match="no object is in view"):
        r.render(views_of([[1.0, 0, 0]], target=(2.0, 0, 0)))
    with pytest.raises(CordexError, match="fx and fy must be positive"):
        ViewBatch(W, H, np.array([[0.0, 50, 48, 36]]), np.array([[1.0, 0, 0, 1, 0, 0, 0]]), [[(0, np.array([0, 0, 0, 1.0, 0, 0, 0]))]])
    with pytest.raises(CordexError, match="positive"):
        ViewBatch(0, H, np.array([[50.0, 50, 48, 36]]), np.array([[1.0, 0, 0, 1, 0, 0, 0]]), [[(0, np.array([0, 0, 0, 1.0, 0, 0, 0]))]])
    empty = generate_object("drill", 0, 0)
    empty.faces = np.zeros((0, 3), np.int64)
    with pytest.raises(CordexError, match="empty mesh"):
        Renderer([empty], device)


def test_render_dataset_is_resumable_and_readable(tmp_path, device, on_cpu):
    a = generate_object("stapler", 0, 0)
    obj = str(tmp_path / "stapler.usda")
    write_object_usd(a, obj)
    cfg = RenderConfig(views=5, width=40, height=30, shard_size=2, points=64, noise="stereo", mode="cube", seed=2)
    out = str(tmp_path / "ds")
    s = render_dataset([obj], out, cfg, device=device)
    assert s["views"] == 5 and s["rendered"] == 5 and s["shards"] == 3 and s["images_per_s"] > 0
    man = json.load(open(os.path.join(out, "manifest.json")))
    assert man["format"] == "cordex-renders" and man["version"] == 2 and [x["views"] for x in man["shards"]] == [2, 2, 1]
    assert {x["object_id"] for x in man["shards"]} == {a.name} and man["objects"][0]["path"] == os.path.join("..", "stapler.usda")
    shard1 = os.path.join(out, man["shards"][1]["file"])
    first = open(shard1, "rb").read()
    # a killed run: a shard written but never recorded, a stray temporary file beside it
    job = json.load(open(os.path.join(out, "job.json")))
    rec = job["stages"]["render"]
    del rec["shards"][f"{a.name}/00001"]
    rec["status"] = "running"
    open(os.path.join(out, "job.json"), "w").write(json.dumps(job))
    stray = os.path.join(os.path.dirname(shard1), ".views_00001.npz.tmp99")
    open(stray, "w").write("partial")
    s2 = render_dataset([obj], out, cfg, device=device)
    assert s2["rendered"] == 2 and s2["kept"] == 3 and not os.path.exists(stray)
    if on_cpu:
        assert open(shard1, "rb").read() == first  # the same bytes
    # a shard changed behind the job's back is not trusted
    with open(shard1, "ab") as f:
        f.write(b"x")
    with pytest.raises(CordexError, match="changed"):
        render_dataset([obj], out, cfg, device=device)
    # every view carries its camera, so any pixel can be checked against the mesh
    ds = RenderDataset(out)
    assert len(ds) == 5 and ds.object_ids == [a.name] and list(ds.views_of(a.name)) == [0, 1, 2, 3, 4]
    z = ds.view(0)
    assert z["object_id"] == a.name and z["depth"].shape == (30, 40) and z["points"].shape == (64, 3)
    k, cp, op = z["intrinsics"], z["cam_pose"], z["object_pose"]
    ys, xs = np.nonzero(z["depth_clean"] > 0)
    y, x = ys[len(ys) // 2], xs[len(xs) // 2]
    pc = z["depth_clean"][y, x] * np.array([(x + 0.5 - k[2]) / k[0], (y + 0.5 - k[3]) / k[1], 1.0])
    pw = quat_to_mat(cp[3:]) @ pc + cp[:3]
    po = quat_to_mat(op[3:]).T @ (pw - op[:3])
    _, dist, _ = trimesh.proximity.closest_point(a.trimesh(), po[None])
    assert dist[0] < 1e-4
    render_dataset([obj], str(tmp_path / "ds2"), cfg, device=device)
    with pytest.raises(CordexError, match="other settings"):
        render_dataset([obj], str(tmp_path / "ds2"), RenderConfig(views=6, width=40, height=30, shard_size=2, points=64,
                                                                  noise="none"), device=device)


def test_render_views_torch_dataset(tmp_path, device):
    import torch

    from cordex_warp.training.data import RenderViews

    objs = []
    for cat in ("drill", "hammer"):
        a = generate_object(cat, 0, 0)
        objs.append(str(tmp_path / f"{cat}.usda"))
        write_object_usd(a, objs[-1])
    render_dataset(objs, str(tmp_path / "ds"), RenderConfig(views=3, width=32, height=24, shard_size=2, points=16), device=device)
    ds = RenderViews(str(tmp_path / "ds"))
    assert len(ds) == 6
    item = ds[4]
    assert item["object_id"] == "hammer_s0_0000" and item["view"] == 1
    assert item["depth"].shape == (1, 24, 32) and item["rgb"].shape == (3, 24, 32) and item["rgb"].dtype == torch.float32
    assert item["mask"].shape == (24, 32) and item["points"].shape == (16, 3) and item["cam_pose"].shape == (7,)
    assert 0.0 <= float(item["rgb"].min()) and float(item["rgb"].max()) <= 1.0
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["depth"].shape == (4, 1, 24, 32) and len(batch["object_id"]) == 4


def test_render_cli(tmp_path, device):
    from click.testing import CliRunner

    from cordex_warp.cli import main

    r = CliRunner()
    assert r.invoke(main, ["objects", "generate", "--category", "glue_gun", "--count", "2", "--out", str(tmp_path / "objs")]).exit_code == 0
    res = r.invoke(main, ["render", "--object", str(tmp_path / "objs"), "--views", "2", "--width", "32", "--height", "24",
                          "--points", "32", "--device", device, "--out", str(tmp_path / "ds"), "--json"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["views"] == 4 and s["out"] == str(tmp_path / "ds") and s["images_per_s"] > 0
    os.makedirs(tmp_path / "empty")
    res = r.invoke(main, ["render", "--object", str(tmp_path / "empty"), "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "no USD files" in res.stderr
