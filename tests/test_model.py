"""The grasp-prediction network and its losses (cordex_warp.training.model / .losses), on the CPU with
the tiny preset: every variant trains a step for both hands; the D(R,O) kernel is symmetric and
positive; the loss terms against oracles (exact distances, exact target log-probabilities, a plane of
anchors); back-projection picks the pixel a point projects to; a tiny model overfits four samples
built from a generated object and real hand poses; pluggable image backbones; bad input."""

import numpy as np
import pytest
import torch

from cordex_warp.errors import CordexError

HANDS = ("inspire", "shadow")
VARIANTS = ("full", "no_image", "no_importance", "no_local_attention", "dro")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(scope="module")
def clouds(hands):
    from cordex_warp.training.recovery import RecoveryConfig, hand_cloud

    return {h: hand_cloud(hands[h], RecoveryConfig(num_points=64)) for h in HANDS}


def _camera(points_obj, rot, depth=0.45):
    """Object points in a camera frame: rotated by ``rot`` (3, 3), ``depth`` metres ahead."""
    return points_obj @ rot.T + np.array([0.0, 0.0, depth])


def _observation(asset, n, rng, size=64):
    """A single view of ``asset``: ``n`` camera-frame surface points facing the camera with outward
    normals, an RGB image (the points' face colours splatted), intrinsics (fx, fy, cx, cy)."""
    from scipy.spatial.transform import Rotation

    from cordex_warp.geometry import surface_samples

    p, nrm, face = surface_samples(asset.vertices, asset.faces, 6 * n, seed=int(rng.integers(1 << 30)))
    rot = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    pc, nc = _camera(p, rot), nrm @ rot.T
    visible = np.nonzero((nc * -pc).sum(1) > 0)[0]
    keep = rng.choice(visible, n, replace=len(visible) < n)
    K = np.array([size * 1.2, size * 1.2, size / 2, size / 2])
    uv = pc[keep, :2] / pc[keep, 2:] * K[:2] + K[2:]
    img = np.full((size, size, 3), 0.5)
    ij = np.clip(uv.astype(int), 0, size - 1)
    img[ij[:, 1], ij[:, 0]] = asset.face_colors[face[keep]]
    return pc[keep], nc[keep], np.moveaxis(img, -1, 0), K


def _grasps(hand, cloud, points, normals, k, rng):
    """``k`` hand clouds (k, P, 3) in random in-limits poses, the root 5-8 cm off observed points."""
    from cordex_warp.transforms import quat_normalize

    i = rng.integers(0, len(points), k)
    rp = points[i] + normals[i] * rng.uniform(0.05, 0.08, (k, 1))
    return cloud.world(hand, rp, quat_normalize(rng.normal(size=(k, 4))), hand.random_q(k, rng))


def _batch(hand, cloud, cfg, b, rng, asset=None):
    """Tensors of ``b`` synthetic samples: points, normals, rgb, intrinsics, hand_target."""
    from cordex_warp.objects import generate_object

    asset = asset if asset is not None else generate_object("spray_bottle", seed=0, index=0)
    obs = [_observation(asset, cfg.num_points, rng) for _ in range(b)]
    target = np.concatenate([_grasps(hand, cloud, o[0], o[1], 1, rng) for o in obs])
    t = lambda k: torch.as_tensor(np.stack([o[k] for o in obs]), dtype=torch.float32)  # noqa: E731
    return t(0), t(1), t(2), t(3), torch.as_tensor(target, dtype=torch.float32)


@pytest.fixture(scope="module")
def spray():
    from cordex_warp.objects import generate_object

    return generate_object("spray_bottle", seed=0, index=0)


# ---------------------------------------------------------------------------------------------- every variant
@pytest.mark.parametrize("variant", VARIANTS)
def test_variant_trains_a_step(variant, hands, clouds, spray, rng):
    from cordex_warp.training.losses import LossWeights, grasp_losses
    from cordex_warp.training.model import GraspPredictor, PredictorConfig

    cfg = PredictorConfig.preset("tiny", variant=variant)
    for h in HANDS:
        cloud = clouds[h]
        model = GraspPredictor(cfg, cloud)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        pts, nrm, rgb, K, target = _batch(hands[h], cloud, cfg, 2, rng, spray)
        out = model(pts, nrm, rgb if cfg.uses_image else None, K, hand_target=target)
        P, n = len(cloud), cfg.num_sampled
        assert out.D.shape == (2, P, n) and out.anchors.shape == (2, n, 3) and out.anchor_normals.shape == (2, n, 3)
        assert out.index.shape == (2, n) and out.index.dtype == torch.long
        assert all(len(set(r.tolist())) == n for r in out.index)  # no anchor twice
        assert torch.equal(out.anchors, pts[torch.arange(2)[:, None], out.index])
        assert out.mu.shape == out.logvar.shape == (2, cfg.latent)
        assert (out.importance is not None) == (variant not in ("no_importance", "dro"))
        if out.importance is not None:
            assert out.importance.shape == (2, cfg.num_points)
        assert bool((out.D > 0).all())
        losses = grasp_losses(out, target, cloud, LossWeights())
        assert set(losses) == {"distance", "kl", "pose", "penetration", "importance", "total"}
        assert all(bool(torch.isfinite(v)) for v in losses.values())
        opt.zero_grad()
        losses["total"].backward()
        grads = [p.grad for p in model.parameters()]
        assert all(g is not None for g in grads), "every parameter takes part"
        assert all(bool(torch.isfinite(g).all()) for g in grads)
        before = [p.detach().clone() for p in model.parameters()]
        opt.step()
        assert any(not torch.equal(a, p) for a, p in zip(before, model.parameters()))
        pred = model.predict(pts, nrm, rgb, K, num=3)
        assert pred.D.shape == (6, P, n) and pred.anchors.shape == (6, n, 3) and pred.index.shape == (6, n)
        assert torch.equal(pred.anchors[3], pred.anchors[5]) and pred.mu is None
        assert not torch.equal(pred.D[3], pred.D[4]), "each grasp draws its own latent"


def test_presets_and_config_errors(clouds):
    from cordex_warp.training.model import GraspPredictor, PredictorConfig

    d = PredictorConfig.preset("default")
    assert (d.num_points, d.num_sampled, d.dim, d.latent, d.kernel_hidden) == (4096, 1024, 256, 64, (300, 100))
    assert PredictorConfig.preset("small", dim=64).dim == 64
    counts = {p: sum(x.numel() for x in GraspPredictor(PredictorConfig.preset(p), clouds["inspire"]).parameters())
              for p in ("tiny", "small", "default")}
    assert counts["tiny"] < counts["small"] < counts["default"]
    for bad, words in ((dict(dim=30, heads=4), "model.heads"), (dict(num_sampled=300), "model.num_sampled"),
                       (dict(variant="nope"), "model.variant"), (dict(image_encoder="torchscript"), "model.backbone_path"),
                       (dict(freeze_backbone=True), "model.freeze_backbone"), (dict(kernel_hidden=(32, 0)), "model.kernel_hidden")):
        with pytest.raises(CordexError, match=words):
            PredictorConfig.preset("tiny", **bad)
    with pytest.raises(CordexError, match="tiny, small, default"):
        PredictorConfig.preset("huge")


# ---------------------------------------------------------------------------------------------- pieces
def test_kernel_symmetric_and_positive(clouds):
    from cordex_warp.training.model import DistanceKernel, GraspPredictor, PredictorConfig

    k = DistanceKernel(16, (24, 8), block=3)
    a, b = torch.randn(2, 5, 16), torch.randn(2, 7, 16)
    kab = k(a, b)
    assert kab.shape == (2, 5, 7)
    torch.testing.assert_close(kab, k(b, a).transpose(1, 2))
    k.block = 0  # the blocked and the one-shot pair grids agree
    torch.testing.assert_close(kab, k(a, b))
    model = GraspPredictor(PredictorConfig.preset("tiny", kernel_block=16), clouds["inspire"])
    x = torch.randn(3, 64, 32) * 30  # the softplus keeps D > 0 even for extreme features
    assert bool((model.cfg.distance_unit * torch.nn.functional.softplus(model.kernel(x, -x)) > 0).all())


def test_farthest_point_sample_matches_numpy(rng):
    from cordex_warp.geometry import farthest_point_sampling
    from cordex_warp.training.model import farthest_point_sample

    x = rng.normal(size=(2, 200, 3))
    got = farthest_point_sample(torch.as_tensor(x), 20, torch.tensor([0, 7]))
    assert got[0].tolist() == farthest_point_sampling(x[0], 20, 0).tolist()
    assert got[1].tolist() == farthest_point_sampling(x[1], 20, 7).tolist()


def test_back_project_picks_the_pixel():
    """A point projecting to the centre of pixel (i, j) of an image of the feature map's size reads
    exactly that pixel's feature (pixel centres at +0.5)."""
    from cordex_warp.training.model import back_project

    H, W = 6, 8
    feat = torch.arange(2 * H * W, dtype=torch.float32).view(1, 2, H, W)
    K = torch.tensor([[5.0, 4.0, 3.7, 2.9]])
    ij = [(0, 0), (7, 5), (3, 2)]
    z = torch.tensor([0.3, 0.5, 1.1])
    u = torch.tensor([i + 0.5 for i, _ in ij])
    v = torch.tensor([j + 0.5 for _, j in ij])
    pts = torch.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[0, 3]) / K[0, 1] * z, z], -1)[None]
    got = back_project(feat, pts, K, (H, W))[0]
    want = torch.stack([feat[0, :, j, i] for i, j in ij])
    torch.testing.assert_close(got, want)
    # a half-size map covering the same image: the same image point reads the bilinear value there
    half = torch.nn.functional.avg_pool2d(feat, 2)
    assert back_project(half, pts, K, (H, W)).shape == (1, 3, 2)


def test_importance_sampling_modes(clouds, hands, spray, rng):
    from cordex_warp.training.model import GraspPredictor, PredictorConfig

    cfg = PredictorConfig.preset("tiny")
    model = GraspPredictor(cfg, clouds["inspire"])
    pts, nrm, rgb, K, _ = _batch(hands["inspire"], clouds["inspire"], cfg, 2, rng, spray)
    det = model(pts, nrm, rgb, K, sample=False)
    top = det.importance.topk(cfg.num_sampled, -1).indices
    assert torch.equal(det.index.sort(-1).values, top.sort(-1).values)
    sampled = model(pts, nrm, rgb, K, sample=True)
    assert not torch.equal(sampled.index.sort(-1).values, top.sort(-1).values)
    again = model(pts, nrm, rgb, K, sample=False)
    torch.testing.assert_close(again.D, det.D)  # deterministic: the prior mean and top-k


# ---------------------------------------------------------------------------------------------- loss oracles
def _exact(cloud, hand, spray, rng, n=128):
    """A Prediction whose D holds the true distances of a hand pose to observed anchors."""
    from cordex_warp.training.model import Prediction

    pts, nrm, _, _ = _observation(spray, n, rng)
    target = torch.as_tensor(_grasps(hand, cloud, pts, nrm, 2, rng), dtype=torch.float32)
    a = torch.as_tensor(pts, dtype=torch.float32)[None].expand(2, -1, -1)
    return Prediction(D=torch.cdist(target, a), anchors=a, anchor_normals=torch.as_tensor(nrm, dtype=torch.float32)[None].expand(2, -1, -1),
                      index=torch.arange(n)[None].expand(2, -1), points=a), target


@pytest.mark.parametrize("hand", HANDS)
def test_exact_distances_give_zero_distance_and_pose_loss(hand, hands, clouds, spray, rng):
    from cordex_warp.training.losses import grasp_losses

    pred, target = _exact(clouds[hand], hands[hand], spray, rng)
    loss = grasp_losses(pred, target, clouds[hand])
    assert float(loss["distance"]) == 0.0
    assert float(loss["pose"]) < 2e-3  # float32 distances; exact multilateration otherwise
    assert float(loss["kl"]) == 0.0 and float(loss["importance"]) == 0.0
    pred.D = pred.D + 0.01
    worse = grasp_losses(pred, target, clouds[hand])
    assert abs(float(worse["distance"]) - 0.01) < 1e-6 and float(worse["pose"]) > 10 * float(loss["pose"])


def test_importance_kl_zero_at_the_target(hands, clouds, spray, rng):
    from cordex_warp.training.losses import LossWeights, grasp_losses, importance_target

    pred, target = _exact(clouds["inspire"], hands["inspire"], spray, rng)
    w = LossWeights(importance_tau=0.03)
    d = torch.cdist(pred.points, target).amin(-1)
    pred.importance = -d / 0.03 + 5.0  # the target's log-probabilities up to a constant
    assert abs(float(grasp_losses(pred, target, clouds["inspire"], w)["importance"])) < 1e-6
    torch.testing.assert_close(importance_target(pred.points, target, 0.03).exp().sum(-1), torch.ones(2))
    pred.importance = torch.zeros_like(d)  # uniform: KL = log N - H(target) > 0
    p = torch.softmax(-d / 0.03, -1)
    want = (p * (p.log() + np.log(d.shape[1]))).sum(-1).mean()
    torch.testing.assert_close(grasp_losses(pred, target, clouds["inspire"], w)["importance"], want)


def test_penetration_behind_a_plane_of_anchors():
    from cordex_warp.training.losses import penetration_depth

    g = torch.linspace(-0.05, 0.05, 11)
    a = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    anchors = torch.cat([a, torch.full((len(a), 1), 0.5)], -1)[None]  # the plane z = 0.5, facing the camera (-z)
    normals = torch.tensor([0.0, 0.0, -1.0]).expand_as(anchors)
    x = torch.tensor([[[0.001, 0.002, 0.51], [0.0, 0.0, 0.49], [0.02, 0.0, 0.5], [0.0, 0.0, 0.6]]])
    d = penetration_depth(x, anchors, normals, within=0.03)[0]
    torch.testing.assert_close(d, torch.tensor([0.01, 0.0, 0.0, 0.0]), atol=1e-6, rtol=0)  # inside, outside, on it, too far


# ---------------------------------------------------------------------------------------------- learning
def test_tiny_model_overfits_four_samples(hands, clouds, spray, rng):
    """250 Adam steps on four fixed samples (a generated spray bottle seen from four sides, a real
    Inspire pose each), all loss terms on: the mean D error falls below 30 % of its initial value, and
    over the near pairs (true distance < 10 cm, the ones multilateration weighs most) below 80 % of
    the error of the best constant (their median); measured 21 % and 64 %. The grasps recovered from
the fitted D put the hand cloud within half the untrained model's distance of the targets
(measured 136 -> 32 mm). (The initial error of the
    near pairs depends on where the untrained softplus happens to start: no bound relative to it.)"""
    from cordex_warp.training.losses import LossWeights, grasp_losses
    from cordex_warp.training.model import GraspPredictor, PredictorConfig

    cfg = PredictorConfig.preset("tiny")
    cloud = clouds["inspire"]
    model = GraspPredictor(cfg, cloud)
    pts, nrm, rgb, K, target = _batch(hands["inspire"], cloud, cfg, 4, rng, spray)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)

    def errors():
        with torch.no_grad():
            out = model(pts, nrm, rgb, K, hand_target=target, sample=False)
            true = torch.cdist(target, out.anchors)
            near = true[true < 0.1]
            return (float((out.D - true).abs().mean()), float((out.D - true).abs()[true < 0.1].mean()),
                    float((near - near.median()).abs().mean()))

    def recovered_error():  # mean distance of the recovered grasps' hand cloud to the target cloud (metres)
        from cordex_warp.training.recovery import GraspRecovery

        with torch.no_grad():
            out = model(pts, nrm, rgb, K, hand_target=target, sample=False)
        res = GraspRecovery(hands["inspire"], cloud=cloud)(out.anchors.double(), out.D.double())
        x = cloud.world(hands["inspire"], res["root_pos"], res["root_quat"], res["q"])
        return float(np.linalg.norm(x - target.double().numpy(), axis=-1).mean())

    first, first_rec = errors(), recovered_error()
    for _ in range(250):
        out = model(pts, nrm, rgb, K, hand_target=target, sample=False)
        loss = grasp_losses(out, target, cloud, LossWeights())["total"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    last, last_rec = errors(), recovered_error()
    assert last[0] < 0.3 * first[0] and last[1] < 0.8 * last[2], (first, last)
    # and the grasps recovered from the fitted D (multilateration, Kabsch, IK) come close to the targets
    assert last_rec < 0.5 * first_rec, (first_rec, last_rec)


# ---------------------------------------------------------------------------------------------- backbones
class _TinyNet(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(3, 12, 3, stride=4, padding=1)

    def forward(self, x):
        return torch.relu(self.conv(x))


@pytest.mark.filterwarnings("ignore:`torch.jit.:DeprecationWarning")  # torch 2.13 deprecates TorchScript; it still loads
def test_torchscript_backbone(tmp_path, hands, clouds, spray, rng):
    from cordex_warp.training.model import GraspPredictor, PredictorConfig

    path = str(tmp_path / "net.pt")
    torch.jit.save(torch.jit.script(_TinyNet()), path)
    cfg = PredictorConfig.preset("tiny", image_encoder="torchscript", backbone_path=path, backbone_resolution=32,
                                 freeze_backbone=True)
    model = GraspPredictor(cfg, clouds["inspire"])
    assert model.image.channels == 12
    model.train()
    assert not model.image.net.training and not any(p.requires_grad for p in model.image.net.parameters())
    pts, nrm, rgb, K, target = _batch(hands["inspire"], clouds["inspire"], cfg, 2, rng, spray)
    out = model(pts, nrm, rgb, K, hand_target=target)
    out.D.sum().backward()
    assert model.semantic[0].weight.grad is not None and bool(torch.isfinite(model.semantic[0].weight.grad).all())
    with pytest.raises(CordexError, match="model.backbone_path"):
        GraspPredictor(PredictorConfig.preset("tiny", image_encoder="torchscript", backbone_path=str(tmp_path / "missing.pt")),
                       clouds["inspire"])
    (tmp_path / "junk.pt").write_text("not a module")
    with pytest.raises(CordexError, match="not a TorchScript module"):
        GraspPredictor(PredictorConfig.preset("tiny", image_encoder="torchscript", backbone_path=str(tmp_path / "junk.pt")),
                       clouds["inspire"])


def test_dinov2_backbone(tmp_path, hands, clouds, spray, rng):
    from cordex_warp.training.model import GraspPredictor, PredictorConfig

    try:
        import transformers
    except ImportError:
        with pytest.raises(CordexError, match="transformers"):
            GraspPredictor(PredictorConfig.preset("tiny", image_encoder="dinov2", backbone_path=str(tmp_path)), clouds["inspire"])
        pytest.skip("transformers is not installed: only the error naming it is checked")
    config = transformers.Dinov2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                                       image_size=56, patch_size=14)
    transformers.Dinov2Model(config).save_pretrained(str(tmp_path / "dino"))
    cfg = PredictorConfig.preset("tiny", image_encoder="dinov2", backbone_path=str(tmp_path / "dino"), backbone_resolution=60)
    model = GraspPredictor(cfg, clouds["inspire"])
    assert model.image.channels == 32 and model.image.size == 56
    pts, nrm, rgb, K, target = _batch(hands["inspire"], clouds["inspire"], cfg, 2, rng, spray)
    out = model(pts, nrm, rgb, K, hand_target=target)
    out.D.sum().backward()
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.image.parameters() if p.grad is not None)
    with pytest.raises(CordexError, match="model.backbone_path"):
        GraspPredictor(PredictorConfig.preset("tiny", image_encoder="dinov2", backbone_path=str(tmp_path / "none")), clouds["inspire"])


# ---------------------------------------------------------------------------------------------- bad input
def test_bad_input_names_it(hands, clouds, spray, rng):
    from cordex_warp.training.losses import grasp_losses
    from cordex_warp.training.model import GraspPredictor, PredictorConfig
    from cordex_warp.training.recovery import RecoveryConfig, hand_cloud

    cfg = PredictorConfig.preset("tiny")
    model = GraspPredictor(cfg, clouds["inspire"])
    pts, nrm, rgb, K, target = _batch(hands["inspire"], clouds["inspire"], cfg, 2, rng, spray)
    with pytest.raises(CordexError, match=r"points .*model.num_points 256"):
        model(pts[:, :100], nrm[:, :100], rgb, K)
    bad = pts.clone()
    bad[0, 3, 2] = float("nan")
    with pytest.raises(CordexError, match="NaN"):
        model(bad, nrm, rgb, K)
    with pytest.raises(CordexError, match="normals"):
        model(pts, nrm[:, :, :2], rgb, K)
    with pytest.raises(CordexError, match="intrinsics"):
        model(pts, nrm, rgb, K[:1])
    with pytest.raises(CordexError, match="rgb None"):
        model(pts, nrm, None, K)
    with pytest.raises(CordexError, match="hand_target"):
        model(pts, nrm, rgb, K, hand_target=target[:, :10])
    with pytest.raises(CordexError, match=r"z \(2, 3\)"):
        model(pts, nrm, rgb, K, z=torch.zeros(2, 3))
    with pytest.raises(CordexError, match="num 0"):
        model.predict(pts, nrm, rgb, K, 0)
    out = model(pts, nrm, rgb, K)
    with pytest.raises(CordexError, match="hand cloud"):
        grasp_losses(out, target, hand_cloud(hands["inspire"], RecoveryConfig(num_points=48)))
    points_only = GraspPredictor(PredictorConfig.preset("tiny", variant="no_image"), clouds["inspire"])
    assert points_only.image is None
    assert points_only(pts, nrm, None, K).D.shape == (2, 64, cfg.num_sampled)
