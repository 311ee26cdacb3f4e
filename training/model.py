"""The CorDex grasp-prediction network (paper Sec. "Grasp Prediction via Multimodal Fusion"), in torch.

From one single-view RGB-D observation of an object (``N`` camera-frame points with normals, the
RGB image and its intrinsics) and the hand's D(R,O) cloud (:class:`~.recovery.HandCloud`, ``P``
points), :class:`GraspPredictor` predicts D(R,O) matrices ``D[b, p, m]``: the distance in metres
of hand point ``p`` (in the grasp) to object anchor ``m``, one of ``N'`` observed points it keeps.
:mod:`.recovery` turns them into grasps. The stages:

1. **Point encoder**: a DGCNN (EdgeConv layers, kNN in xyz, then in feature space) over the ``N``
   points (xyz relative to their centroid, and normals).
2. **Image encoder**: a CNN trained from scratch (output stride 4), or a local pretrained backbone
   (a TorchScript module, or a DINOv2 folder through ``transformers``); its feature map is
   back-projected onto the points (pinhole projection, bilinear ``grid_sample``).
3. **Importance-aware sampling** ``N -> N'``: a one-layer transformer predicts a logit per point;
   training keeps ``N'`` points by Gumbel-top-k (sampling without replacement from the softmax),
   inference the top ``N'``. It is trained only through the importance loss
   (:mod:`.losses`). Without it: farthest-point sampling.
4. **Local-global fusion**: local cross-attention of each kept point's geometric feature over the
   semantic features of its nearest observed points and the reverse, within an adaptive radius;
   then global self-attention; local and global features joined.
5. **Hand features** (a DGCNN over the canonical hand cloud) and hand-object cross-attention both ways.
6. **CVAE**: a latent ``z`` conditions the decoder; training draws it from ``q(z | observation,
   hand cloud in the grasp)``, inference from the prior ``N(0, I)``.
7. **D(R,O) kernel**: ``D = unit * softplus(MLP([h_p, o_m]) + MLP([o_m, h_p]))``, in blocks of anchors.

:class:`Variant` selects the paper's ablations and the D(R,O) baseline (Wei et al. 2024). Lengths
inside the network are in units of :attr:`PredictorConfig.distance_unit`; inputs and outputs are in metres.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from cordex_warp.config import Choice, setting, validate
from cordex_warp.errors import CordexError

from .recovery import HandCloud


class ImageEncoder(Choice):
    """Where the image features come from."""

    CNN = "cnn"  # a small CNN trained from scratch with the rest
    TORCHSCRIPT = "torchscript"  # a torch.jit.save'd module: (B, 3, H, W) in [0, 1] -> (B, C, h, w)
    DINOV2 = "dinov2"  # a local HuggingFace DINOv2 folder (patch tokens as the map)


class Variant(Choice):
    """The full model, its ablations (paper Table III) and the D(R,O) baseline."""

    FULL = "full"
    NO_IMAGE = "no_image"  # points only: the semantic stream is the geometric one
    NO_IMPORTANCE = "no_importance"  # farthest-point sampling instead of importance-aware sampling
    NO_LOCAL_ATTENTION = "no_local_attention"  # kept points' geometric and semantic features concatenated
    DRO = "dro"  # D(R,O): FPS to N', DGCNN, transformer, cross-attention, CVAE, kernel


_PRESETS = {
    "tiny": dict(num_points=256, num_sampled=64, dim=32, knn=8, heads=2, local_neighbours=4, local_keys=8, global_layers=1,
                 cross_layers=1, latent=8, kernel_hidden=(32, 16), kernel_block=0),
    "small": dict(num_points=1024, num_sampled=256, dim=128, knn=16, heads=4, local_neighbours=8, local_keys=32, global_layers=2,
                  cross_layers=1, latent=32, kernel_hidden=(128, 64), kernel_block=0),
    "default": {},
}


@dataclass(kw_only=True)
class PredictorConfig:
    """Architecture of the grasp-prediction network (section ``model``). :meth:`preset` gives the
    ``tiny`` (CPU tests), ``small`` (trains usefully in minutes on one GPU) and ``default`` (the
    paper's sizes) configurations."""

    SECTION: ClassVar[str] = "model"
    variant: Variant = setting(Variant.FULL, choices=Variant,
                               help="full; an ablation (no_image, no_importance, no_local_attention); or dro, the D(R,O) "
                                    "baseline (points only, FPS, no local attention)")
    num_points: int = setting(4096, min=16, max=65536, help="N: observed object points per input (camera frame)")
    num_sampled: int = setting(1024, min=8, max=65536, help="N': object points kept as D(R,O) anchors (importance-aware "
                               "sampling, or FPS without it)")
    dim: int = setting(256, min=8, max=4096, help="feature width of every point, hand and attention stage")
    knn: int = setting(20, min=2, max=128, help="neighbours of each point in the DGCNN EdgeConv layers")
    heads: int = setting(4, min=1, max=64, help="attention heads (dim must be a multiple)")
    local_neighbours: int = setting(16, min=1, max=1024,
                                    help="adaptive radius: the distance of a kept point to its local_neighbours-th nearest kept "
                                         "point (larger where the kept points are sparse) times radius_scale")
    local_keys: int = setting(64, min=1, max=1024, help="local attention: each kept point attends at most its local_keys nearest "
                              "observed points; those beyond its adaptive radius are masked (the nearest always kept)")
    radius_scale: float = setting(1.0, min=0, min_exclusive=True, help="adaptive radius factor (unitless)")
    importance_layers: int = setting(1, min=1, max=8, cli=False, help="self-attention layers of the importance predictor")
    global_layers: int = setting(2, min=0, max=32, help="global self-attention layers over the kept points")
    cross_layers: int = setting(1, min=1, max=32, help="hand-object cross-attention layers (both directions)")
    latent: int = setting(64, min=1, max=1024, help="CVAE latent dimension")
    kernel_hidden: tuple[int, ...] = setting((300, 100), cli=False, help="hidden widths of the D(R,O) kernel MLP")
    kernel_block: int = setting(256, min=0, max=65536, cli=False,
                                help="anchors per block of the kernel (recomputed in backward to save memory); 0: all at once")
    distance_unit: float = setting(0.1, min=0, min_exclusive=True, cli=False,
                                   help="metres: the network's length unit (input positions are divided by it, D is predicted "
                                        "in it)")
    image_encoder: ImageEncoder = setting(ImageEncoder.CNN, choices=ImageEncoder,
                                          help="cnn (trained from scratch), torchscript or dinov2 (a local backbone at "
                                               "backbone_path)")
    backbone_path: str = setting("", help="local path of the torchscript file or DINOv2 folder (nothing is downloaded)")
    backbone_resolution: int = setting(224, min=14, max=4096, cli=False,
                                       help="pixels: the RGB image is resized to this square for a torchscript or dinov2 "
                                            "backbone (dinov2: rounded down to a multiple of its patch size)")
    freeze_backbone: bool = setting(False, help="keep the torchscript / dinov2 backbone's weights fixed (eval mode, no gradients)")

    def __post_init__(self):
        validate(self)
        if not self.kernel_hidden or any(h < 1 for h in self.kernel_hidden):
            raise CordexError(f"model.kernel_hidden {list(self.kernel_hidden)}", "needs one or more positive widths")
        if self.dim % self.heads:
            raise CordexError(f"model.dim {self.dim}", f"must be a multiple of model.heads ({self.heads})")
        if self.num_sampled > self.num_points:
            raise CordexError(f"model.num_sampled {self.num_sampled}", f"must be <= model.num_points ({self.num_points})")
        if self.knn > self.num_sampled:
            raise CordexError(f"model.knn {self.knn}", f"must be <= model.num_sampled ({self.num_sampled})")
        if self.local_neighbours >= self.num_sampled:
            raise CordexError(f"model.local_neighbours {self.local_neighbours}", f"must be < model.num_sampled ({self.num_sampled})")
        if self.local_keys > self.num_points:
            raise CordexError(f"model.local_keys {self.local_keys}", f"must be <= model.num_points ({self.num_points})")
        if self.image_encoder != ImageEncoder.CNN and self.uses_image and not self.backbone_path:
            raise CordexError("model.backbone_path", f"needs a local path for model.image_encoder {self.image_encoder}")
        if self.freeze_backbone and self.image_encoder == ImageEncoder.CNN:
            raise CordexError("model.freeze_backbone", "the cnn image encoder is trained from scratch: freezing it keeps "
                                                       "random features (use torchscript or dinov2)")

    @classmethod
    def preset(cls, name: str, **overrides) -> PredictorConfig:
        """The ``tiny``, ``small`` or ``default`` configuration, with ``overrides`` (field values) on top."""
        if name not in _PRESETS:
            raise CordexError(f"model preset '{name}'", f"choose one of {', '.join(_PRESETS)}")
        return cls(**{**_PRESETS[name], **overrides})

    @property
    def uses_image(self) -> bool:
        return self.variant not in (Variant.NO_IMAGE, Variant.DRO)

    @property
    def uses_importance(self) -> bool:
        return self.variant not in (Variant.NO_IMPORTANCE, Variant.DRO)

    @property
    def uses_local_attention(self) -> bool:
        return self.variant not in (Variant.NO_LOCAL_ATTENTION, Variant.DRO)


@dataclass
class Prediction:
    """The network's output for ``B`` grasps (camera frame, metres).

    ``D`` (B, P, N') predicted distances of the hand cloud's points to the anchors; ``anchors``
    (B, N', 3) and ``anchor_normals`` (B, N', 3) the kept observed points and their normals;
    ``index`` (B, N') long, their indices among the ``N`` observed ``points`` (B, N, 3);
    ``importance`` (B, N) the importance logits (None without importance-aware sampling); ``mu`` /
    ``logvar`` (B, latent) the CVAE posterior (None without a target hand)."""

    D: torch.Tensor
    anchors: torch.Tensor
    anchor_normals: torch.Tensor
    index: torch.Tensor
    points: torch.Tensor
    importance: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    logvar: torch.Tensor | None = None


# ---------------------------------------------------------------------------------------------- point helpers
def gather_points(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows of ``x`` (B, N, C) at ``index`` (B, ...) long: (B, ..., C)."""
    flat = index.reshape(index.shape[0], -1)
    out = torch.gather(x, 1, flat[..., None].expand(-1, -1, x.shape[-1]))
    return out.reshape(*index.shape, x.shape[-1])


def nearest(query: torch.Tensor, ref: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Distances (B, M, k) ascending and indices (B, M, k) of the ``k`` nearest rows of ``ref``
    (B, N, C) to each row of ``query`` (B, M, C) (no gradient)."""
    with torch.no_grad():
        return torch.cdist(query, ref).topk(min(k, ref.shape[1]), dim=-1, largest=False)


def farthest_point_sample(x: torch.Tensor, n: int, start: torch.Tensor | None = None) -> torch.Tensor:
    """Indices (B, n) of ``n`` greedy farthest-point samples of ``x`` (B, N, 3), starting at
    ``start`` (B,) long (default: point 0)."""
    B, N = x.shape[:2]
    with torch.no_grad():
        idx = torch.empty(B, n, dtype=torch.long, device=x.device)
        cur = torch.zeros(B, dtype=torch.long, device=x.device) if start is None else start
        d = torch.full((B, N), float("inf"), dtype=x.dtype, device=x.device)
        rows = torch.arange(B, device=x.device)
        for i in range(n):
            idx[:, i] = cur
            d = torch.minimum(d, (x - x[rows, cur][:, None]).square().sum(-1))
            cur = d.argmax(-1)
    return idx


def _groups(c: int) -> int:
    return 8 if c % 8 == 0 else 1


# ---------------------------------------------------------------------------------------------- point encoder
class EdgeConv(nn.Module):
    """``max_j LeakyReLU(LN(theta (x_j - x_i) + phi x_i))`` over the neighbours ``j`` of each point
    (computed per point first: ``theta x_j + (phi - theta) x_i``)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.theta = nn.Linear(cin, cout, bias=False)
        self.phi = nn.Linear(cin, cout)
        self.norm = nn.LayerNorm(cout)

    def forward(self, x: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
        t = self.theta(x)
        e = gather_points(t, nbr) + (self.phi(x) - t)[:, :, None]
        return F.leaky_relu(self.norm(e), 0.2).amax(2)


class DGCNN(nn.Module):
    """Dynamic graph CNN (Wang et al. 2019): EdgeConv layers of widths ``dim/4, dim/4, dim/2``, the
    first over the kNN graph of the positions, the next ones over that of the previous layer's
    features; their outputs and their max over the points (global context) give ``dim`` features per point."""

    def __init__(self, cin: int, dim: int, k: int):
        super().__init__()
        widths = (max(dim // 4, 4), max(dim // 4, 4), max(dim // 2, 4))
        self.k = k
        self.layers = nn.ModuleList(EdgeConv(a, b) for a, b in zip((cin,) + widths[:-1], widths))
        self.out = nn.Sequential(nn.Linear(2 * sum(widths), dim), nn.LayerNorm(dim), nn.LeakyReLU(0.2), nn.Linear(dim, dim))

    def forward(self, xyz: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Features (B, N, dim) of points ``xyz`` (B, N, 3) with input features ``x`` (B, N, cin)."""
        nbr = nearest(xyz, xyz, self.k)[1]
        outs = []
        for i, layer in enumerate(self.layers):
            if i:
                nbr = nearest(x, x, self.k)[1]
            x = layer(x, nbr)
            outs.append(x)
        h = torch.cat(outs, -1)
        return self.out(torch.cat([h, h.amax(1, keepdim=True).expand_as(h)], -1))


# ---------------------------------------------------------------------------------------------- image encoders
class _Residual(nn.Module):
    def __init__(self, c: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.GroupNorm(_groups(c), c), nn.ReLU(),
                                  nn.Conv2d(c, c, 3, padding=1, bias=False), nn.GroupNorm(_groups(c), c))

    def forward(self, x):
        return F.relu(x + self.body(x))


class ConvEncoder(nn.Module):
    """A small CNN trained from scratch: (B, 3, H, W) in [0, 1] -> (B, dim, H/4, W/4), the stride-4
    features joined with upsampled stride-8 ones (a wider receptive field)."""

    def __init__(self, dim: int):
        super().__init__()
        c1, c2 = max(dim // 4, 8), max(dim // 2, 8)
        self.stem = nn.Sequential(nn.Conv2d(3, c1, 5, stride=2, padding=2, bias=False), nn.GroupNorm(_groups(c1), c1), nn.ReLU(),
                                  nn.Conv2d(c1, c2, 3, stride=2, padding=1, bias=False), nn.GroupNorm(_groups(c2), c2), nn.ReLU(),
                                  _Residual(c2))
        self.down = nn.Sequential(nn.Conv2d(c2, dim, 3, stride=2, padding=1, bias=False), nn.GroupNorm(_groups(dim), dim), nn.ReLU(),
                                  _Residual(dim))
        self.fuse = nn.Conv2d(c2 + dim, dim, 1)
        self.channels = dim

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        f4 = self.stem(rgb - 0.5)
        f8 = F.interpolate(self.down(f4), size=f4.shape[-2:], mode="bilinear", align_corners=False)
        return self.fuse(torch.cat([f4, f8], 1))


class _Backbone(nn.Module):
    """A pretrained backbone behind a fixed square input size; frozen ones stay in eval mode without gradients."""

    def __init__(self, net: nn.Module, size: int, frozen: bool):
        super().__init__()
        self.net, self.size, self.frozen = net, size, frozen
        if frozen:
            for p in self.net.parameters():
                p.requires_grad_(False)
            self.net.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        if self.frozen:
            self.net.eval()
        return self

    def resized(self, rgb: torch.Tensor) -> torch.Tensor:
        return F.interpolate(rgb, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=True)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return self.features(self.resized(rgb))


class TorchScriptBackbone(_Backbone):
    """A ``torch.jit.save``'d module mapping (B, 3, S, S) in [0, 1] to a feature map (B, C, h, w)."""

    def __init__(self, path: str, size: int, frozen: bool):
        if not os.path.isfile(path):
            raise CordexError(f"model.backbone_path '{path}'", "no such file (model.image_encoder torchscript needs a "
                                                               "torch.jit.save'd module)")
        try:
            net = torch.jit.load(path, map_location="cpu")
        except (RuntimeError, ValueError) as e:
            raise CordexError(f"model.backbone_path '{path}'", f"not a TorchScript module: {str(e).splitlines()[0][:160]}") from None
        super().__init__(net, size, frozen)
        with torch.no_grad():
            probe = self.net(torch.zeros(1, 3, size, size))
        if not isinstance(probe, torch.Tensor) or probe.ndim != 4:
            raise CordexError(f"model.backbone_path '{path}'", "the module must return one (B, C, h, w) feature map")
        self.channels = int(probe.shape[1])

    def features(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class Dinov2Backbone(_Backbone):
    """A DINOv2 model in a local HuggingFace folder; its patch tokens as a (B, C, S/14, S/14) map
    (ImageNet-normalised input, the class and register tokens dropped)."""

    def __init__(self, path: str, size: int, frozen: bool):
        try:
            from transformers import AutoModel
        except ImportError:
            raise CordexError("model.image_encoder dinov2", "needs the transformers package (pip install transformers); "
                                                            "or use cnn or torchscript") from None
        if not os.path.isdir(path):
            raise CordexError(f"model.backbone_path '{path}'", "no such folder (model.image_encoder dinov2 needs a local "
                                                               "HuggingFace model folder)")
        try:
            net = AutoModel.from_pretrained(path, local_files_only=True)
        except (OSError, ValueError) as e:
            raise CordexError(f"model.backbone_path '{path}'", f"cannot load a DINOv2 model: {str(e).splitlines()[0][:160]}") from None
        patch = int(net.config.patch_size)
        if size < patch:
            raise CordexError(f"model.backbone_resolution {size}", f"must be at least the patch size {patch}")
        super().__init__(net, size // patch * patch, frozen)
        self.grid = self.size // patch
        self.channels = int(net.config.hidden_size)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.net(pixel_values=(x - self.mean) / self.std).last_hidden_state[:, -self.grid * self.grid:]
        return tokens.transpose(1, 2).unflatten(-1, (self.grid, self.grid))


def image_encoder(cfg: PredictorConfig) -> nn.Module:
    """The image encoder ``cfg`` names; it has ``channels`` (C of its (B, C, h, w) output)."""
    if cfg.image_encoder == ImageEncoder.TORCHSCRIPT:
        return TorchScriptBackbone(cfg.backbone_path, cfg.backbone_resolution, cfg.freeze_backbone)
    if cfg.image_encoder == ImageEncoder.DINOV2:
        return Dinov2Backbone(cfg.backbone_path, cfg.backbone_resolution, cfg.freeze_backbone)
    return ConvEncoder(cfg.dim)


def back_project(feat: torch.Tensor, points: torch.Tensor, intrinsics: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Features (B, N, C) at the pixels of camera-frame points (B, N, 3), bilinear from a feature map
    (B, C, h, w) that covers the whole (H, W) = ``size`` image with intrinsics (B, 4) fx, fy, cx, cy
    (pixels; OpenCV: x right, y down, z forward; pixel (i, j) spans [i, i + 1) x [j, j + 1)).
    Points outside the image get zeros."""
    fx, fy, cx, cy = intrinsics[:, None].unbind(-1)
    z = points[..., 2].clamp_min(1e-6)
    u = points[..., 0] / z * fx + cx
    v = points[..., 1] / z * fy + cy
    grid = torch.stack([2 * u / size[1] - 1, 2 * v / size[0] - 1], -1)[:, None]  # (B, 1, N, 2)
    return F.grid_sample(feat, grid.to(feat.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)[:, :, 0].transpose(1, 2)


# ---------------------------------------------------------------------------------------------- attention
class Attention(nn.Module):
    """Pre-norm residual multi-head attention of ``x`` over ``context`` (over itself without one),
    then a pre-norm residual MLP."""

    def __init__(self, dim: int, heads: int, cross: bool = False):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim) if cross else None
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None) -> torch.Tensor:
        q = self.norm_q(x)
        kv = q if context is None else self.norm_kv(context)
        x = x + self.attn(q, kv, kv, need_weights=False)[0]
        return x + self.ff(self.norm_ff(x))


class LocalAttention(nn.Module):
    """Multi-head attention of each query (B, M, dim) over its own ``K`` keys (B, M, K, dim), with
    their offsets from the query (B, M, K, 3) in units of the query's radius as a position encoding
    and a mask (B, M, K) of the keys it may see; pre-norm residual, then a residual MLP."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm_q, self.norm_k = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.pos = nn.Sequential(nn.Linear(3, dim), nn.GELU(), nn.Linear(dim, dim))
        self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x: torch.Tensor, keys: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        B, M, K, C = keys.shape
        h = self.heads
        q = self.q(self.norm_q(x)).view(B, M, h, C // h)
        kv = self.norm_k(keys) + self.pos(offset)
        k, v = self.k(kv).view(B, M, K, h, C // h), self.v(kv).view(B, M, K, h, C // h)
        logit = torch.einsum("bmhc,bmkhc->bmhk", q, k) / math.sqrt(C // h)
        a = logit.masked_fill(~mask[:, :, None], float("-inf")).softmax(-1)
        x = x + self.o(torch.einsum("bmhk,bmkhc->bmhc", a, v).reshape(B, M, C))
        return x + self.ff(self.norm_ff(x))


class CrossLayer(nn.Module):
    """One hand-object layer: self-attention in each stream, then each stream's cross-attention
    over the other (both from the same inputs)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.hand_self, self.obj_self = Attention(dim, heads), Attention(dim, heads)
        self.hand_cross, self.obj_cross = Attention(dim, heads, cross=True), Attention(dim, heads, cross=True)

    def forward(self, hand: torch.Tensor, obj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        hand, obj = self.hand_self(hand), self.obj_self(obj)
        return self.hand_cross(hand, obj), self.obj_cross(obj, hand)


# ---------------------------------------------------------------------------------------------- D(R,O) kernel
class DistanceKernel(nn.Module):
    """The symmetric D(R,O) pair kernel ``k(a, b) = MLP([a, b]) + MLP([b, a])`` over all pairs of two
    feature sets; the first linear layer is applied per point (``W [a; b] = W_a a + W_b b``), the rest
    per pair in blocks of ``block`` columns (recomputed in backward when gradients are on)."""

    def __init__(self, dim: int, hidden: tuple[int, ...], block: int = 0):
        super().__init__()
        self.dim, self.block = dim, block
        self.first = nn.Linear(2 * dim, hidden[0])
        rest: list[nn.Module] = []
        for a, b in zip(hidden, hidden[1:] + (1,)):
            rest += [nn.LeakyReLU(0.2), nn.Linear(a, b)]
        self.rest = nn.Sequential(*rest)

    def _pairs(self, a1, a2, b1, b2):
        # a1 = W_a a, a2 = W_b a (B, P, H); b1, b2 likewise for b (B, M, H)
        ab = self.rest(a1[:, :, None] + b2[:, None] + self.first.bias)
        ba = self.rest(b1[:, None] + a2[:, :, None] + self.first.bias)
        return (ab + ba)[..., 0]

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``k(a_p, b_m)`` (B, P, M) for features ``a`` (B, P, dim) and ``b`` (B, M, dim)."""
        wa, wb = self.first.weight[:, :self.dim], self.first.weight[:, self.dim:]
        a1, a2, b1, b2 = a @ wa.T, a @ wb.T, b @ wa.T, b @ wb.T
        M = b.shape[1]
        step = self.block if 0 < self.block < M else M
        if step == M:
            return self._pairs(a1, a2, b1, b2)
        blocks = []
        for s in range(0, M, step):
            args = (a1, a2, b1[:, s:s + step], b2[:, s:s + step])
            blocks.append(checkpoint(self._pairs, *args, use_reentrant=False) if torch.is_grad_enabled() else self._pairs(*args))
        return torch.cat(blocks, -1)


# ---------------------------------------------------------------------------------------------- the network
@dataclass
class _Observation:
    """An observation's encoding: the kept points' object features (B, N', dim) before the latent,
    in network units relative to ``centre`` (B, 1, 3), camera-frame metres."""

    features: torch.Tensor
    anchors: torch.Tensor
    anchor_normals: torch.Tensor
    index: torch.Tensor
    points: torch.Tensor
    importance: torch.Tensor | None
    centre: torch.Tensor


class GraspPredictor(nn.Module):
    """The CorDex grasp-prediction network for one hand (its D(R,O) ``cloud``); see the module docstring.

    The canonical hand points (``cloud.canonical``, root frame at the open pose) and their link
    indices are buffers ``hand_points`` (P, 3) and ``hand_links`` (P,)."""

    def __init__(self, cfg: PredictorConfig, cloud: HandCloud):
        super().__init__()
        self.cfg = cfg
        self.num_hand_points = len(cloud)
        self.register_buffer("hand_points", torch.as_tensor(cloud.canonical, dtype=torch.float32))
        self.register_buffer("hand_links", torch.as_tensor(cloud.link, dtype=torch.long))
        d, h = cfg.dim, cfg.heads
        self.point_encoder = DGCNN(6, d, cfg.knn)
        self.image = None
        if cfg.uses_image:
            self.image = image_encoder(cfg)
            self.semantic = nn.Sequential(nn.Linear(self.image.channels, d), nn.LayerNorm(d), nn.GELU(), nn.Linear(d, d))
        if cfg.uses_importance:
            self.importance_in = nn.Linear(2 * d, d)
            self.importance_layers = nn.ModuleList(Attention(d, h) for _ in range(cfg.importance_layers))
            self.importance_out = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 1))
        if cfg.uses_local_attention:
            self.local_geometric, self.local_semantic = LocalAttention(d, h), LocalAttention(d, h)
        if cfg.variant != Variant.DRO:
            self.local_fuse = nn.Linear(2 * d, d)
            self.position = nn.Sequential(nn.Linear(3, d), nn.GELU(), nn.Linear(d, d))
            self.unify = nn.Linear(2 * d, d)
        self.global_layers = nn.ModuleList(Attention(d, h) for _ in range(cfg.global_layers))
        self.hand_encoder = DGCNN(3, d, cfg.knn)
        self.posterior_in = nn.Sequential(nn.Linear(d + 3, d), nn.LayerNorm(d), nn.GELU(), nn.Linear(d, d))
        self.posterior_attn = Attention(d, h, cross=True)
        self.posterior_out = nn.Linear(2 * d, 2 * cfg.latent)
        self.latent_in = nn.Linear(d + cfg.latent, d)
        self.cross_layers = nn.ModuleList(CrossLayer(d, h) for _ in range(cfg.cross_layers))
        self.kernel = DistanceKernel(d, tuple(cfg.kernel_hidden), cfg.kernel_block)

    # ------------------------------------------------------------------ input checks
    def _check(self, points, normals, rgb, intrinsics):
        cfg = self.cfg
        if not isinstance(points, torch.Tensor) or points.ndim != 3 or points.shape[1:] != (cfg.num_points, 3):
            shape = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
            raise CordexError(f"points {shape}", f"expected (B, {cfg.num_points}, 3) camera-frame metres (model.num_points "
                                                 f"{cfg.num_points}: sample each observation to that many points)")
        B = points.shape[0]
        if not bool(torch.isfinite(points).all()):
            raise CordexError("points", "contain NaN or inf (missing depth samples): resample or drop those observations")
        if not isinstance(normals, torch.Tensor) or normals.shape != points.shape:
            raise CordexError(f"normals {tuple(getattr(normals, 'shape', ()))}", f"expected {tuple(points.shape)} like the points")
        if not isinstance(intrinsics, torch.Tensor) or intrinsics.shape != (B, 4):
            raise CordexError(f"intrinsics {tuple(getattr(intrinsics, 'shape', ()))}", f"expected ({B}, 4) fx, fy, cx, cy in pixels")
        if self.image is not None:
            if not isinstance(rgb, torch.Tensor) or rgb.ndim != 4 or rgb.shape[:2] != (B, 3) or min(rgb.shape[2:]) < 8:
                raise CordexError(f"rgb {tuple(getattr(rgb, 'shape', ())) if rgb is not None else None}",
                                  f"expected ({B}, 3, H, W) in [0, 1], H and W >= 8 (model.variant {cfg.variant} uses the image)")

    # ------------------------------------------------------------------ encoder
    def _sample(self, x: torch.Tensor, logits: torch.Tensor | None, sample: bool) -> torch.Tensor:
        n = self.cfg.num_sampled
        if logits is not None:
            score = logits.detach()
            if sample:  # Gumbel-top-k: n draws without replacement from softmax(logits)
                u = torch.rand_like(score).clamp(1e-10, 1 - 1e-7)
                score = score - torch.log(-torch.log(u))
            return score.topk(n, dim=-1).indices
        start = torch.randint(0, x.shape[1], (x.shape[0],), device=x.device) if sample else None
        return farthest_point_sample(x, n, start)

    def _local(self, geo: torch.Tensor, sem: torch.Tensor, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """Local cross-attention of the kept points (both directions) within the adaptive radius; (B, N', dim)."""
        cfg = self.cfg
        xs = gather_points(x, index)
        rad = cfg.radius_scale * nearest(xs, xs, cfg.local_neighbours + 1)[0][..., -1:]  # (B, N', 1), itself first
        dist, nbr = nearest(xs, x, cfg.local_keys)
        mask = dist <= rad
        mask[..., 0] = True
        offset = (gather_points(x, nbr) - xs[:, :, None]) / rad[..., None].clamp_min(1e-6)
        g = self.local_geometric(gather_points(geo, index), gather_points(sem, nbr), offset, mask)
        s = self.local_semantic(gather_points(sem, index), gather_points(geo, nbr), offset, mask)
        return self.local_fuse(torch.cat([g, s], -1))

    def _observe(self, points, normals, rgb, intrinsics, sample: bool) -> _Observation:
        cfg = self.cfg
        centre = points.mean(1, keepdim=True)
        x = (points - centre) / cfg.distance_unit
        logits = None
        if cfg.variant == Variant.DRO:  # D(R,O): subsample first, encode the kept points only
            index = self._sample(x, None, sample)
            xs = gather_points(x, index)
            obj = self.point_encoder(xs, torch.cat([xs, gather_points(normals, index)], -1))
            for layer in self.global_layers:
                obj = layer(obj)
        else:
            geo = self.point_encoder(x, torch.cat([x, normals], -1))
            sem = geo
            if self.image is not None:
                feat = self.image(rgb)
                sem = self.semantic(back_project(feat, points, intrinsics, tuple(rgb.shape[-2:])))
            if cfg.uses_importance:
                t = self.importance_in(torch.cat([geo, sem], -1))
                for layer in self.importance_layers:
                    t = layer(t)
                logits = self.importance_out(t)[..., 0]
            index = self._sample(x, logits, sample)
            if cfg.uses_local_attention:
                local = self._local(geo, sem, x, index)
            else:
                local = self.local_fuse(torch.cat([gather_points(geo, index), gather_points(sem, index)], -1))
            local = local + self.position(gather_points(x, index))
            glob = local
            for layer in self.global_layers:
                glob = layer(glob)
            obj = self.unify(torch.cat([local, glob], -1))
        return _Observation(features=obj, anchors=gather_points(points, index), anchor_normals=gather_points(normals, index),
                            index=index, points=points, importance=logits, centre=centre)

    def _hand_features(self, batch: int) -> torch.Tensor:
        x = self.hand_points[None] / self.cfg.distance_unit
        return self.hand_encoder(x, x).expand(batch, -1, -1)

    def _posterior(self, obj: torch.Tensor, hand: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t = self.posterior_attn(self.posterior_in(torch.cat([hand, target], -1)), obj)
        mu, logvar = self.posterior_out(torch.cat([t.mean(1), t.amax(1)], -1)).chunk(2, -1)
        return mu, logvar.clamp(-10.0, 10.0)

    def _decode(self, obj: torch.Tensor, hand: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        obj = self.latent_in(torch.cat([obj, z[:, None].expand(-1, obj.shape[1], -1)], -1))
        for layer in self.cross_layers:
            hand, obj = layer(hand, obj)
        return self.cfg.distance_unit * F.softplus(self.kernel(hand, obj))

    # ------------------------------------------------------------------ API
    def forward(self, points: torch.Tensor, normals: torch.Tensor, rgb: torch.Tensor | None, intrinsics: torch.Tensor,
                hand_target: torch.Tensor | None = None, z: torch.Tensor | None = None, sample: bool = True) -> Prediction:
        """D(R,O) predictions for ``B`` observations: ``points`` (B, N, 3) camera frame, metres, N =
        ``cfg.num_points``; ``normals`` (B, N, 3) outward unit normals (may be zeros); ``rgb`` (B, 3,
        H, W) in [0, 1] (ignored, may be None, by the variants without image); ``intrinsics`` (B, 4)
        fx, fy, cx, cy in pixels of ``rgb``.

        ``hand_target`` (B, P, 3): the hand cloud in the grasp pose, camera frame, metres (training):
        the posterior ``q(z | ...)`` gives ``mu``/``logvar`` and ``z`` (``mu + sigma eps`` when
        ``sample``, else ``mu``). Without it ``z`` comes from the prior (``N(0, I)`` when ``sample``,
        else 0). A given ``z`` (B, latent) overrides both. ``sample``: stochastic anchor selection
        (Gumbel-top-k of the importance, or FPS from a random start) rather than deterministic."""
        self._check(points, normals, rgb, intrinsics)
        B = points.shape[0]
        obs = self._observe(points, normals, rgb, intrinsics, sample)
        hand = self._hand_features(B)
        mu = logvar = None
        if hand_target is not None:
            if not isinstance(hand_target, torch.Tensor) or hand_target.shape != (B, self.num_hand_points, 3):
                raise CordexError(f"hand_target {tuple(getattr(hand_target, 'shape', ()))}",
                                  f"expected ({B}, {self.num_hand_points}, 3): the hand cloud in the grasp pose, camera frame")
            mu, logvar = self._posterior(obs.features, hand, (hand_target - obs.centre) / self.cfg.distance_unit)
        if z is not None:
            if not isinstance(z, torch.Tensor) or z.shape != (B, self.cfg.latent):
                raise CordexError(f"z {tuple(getattr(z, 'shape', ()))}", f"expected ({B}, {self.cfg.latent}) (model.latent)")
        elif mu is not None:
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        else:
            z = obs.features.new_zeros(B, self.cfg.latent)
            if sample:
                z.normal_()
        D = self._decode(obs.features, hand, z)
        return Prediction(D=D, anchors=obs.anchors, anchor_normals=obs.anchor_normals, index=obs.index, points=points,
                          importance=obs.importance, mu=mu, logvar=logvar)

    @torch.no_grad()
    def predict(self, points: torch.Tensor, normals: torch.Tensor, rgb: torch.Tensor | None, intrinsics: torch.Tensor,
                num: int) -> Prediction:
        """``num`` grasps per observation (inputs as :meth:`forward`): the observation is encoded once
        (deterministic anchors), ``num`` latents are drawn from the prior; D (B * num, P, N') and the
        other fields repeated per grasp, observation-major (grasp ``b * num + i``)."""
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise CordexError(f"num {num!r}", "grasps per observation must be a positive integer")
        self._check(points, normals, rgb, intrinsics)
        B = points.shape[0]
        obs = self._observe(points, normals, rgb, intrinsics, sample=False)
        rep = lambda t: None if t is None else t.repeat_interleave(num, 0)  # noqa: E731
        z = torch.randn(B * num, self.cfg.latent, device=points.device, dtype=obs.features.dtype)
        D = self._decode(rep(obs.features), self._hand_features(B * num), z)
        return Prediction(D=D, anchors=rep(obs.anchors), anchor_normals=rep(obs.anchor_normals), index=rep(obs.index),
                          points=rep(obs.points), importance=rep(obs.importance))


__all__ = ["PredictorConfig", "Variant", "ImageEncoder", "Prediction", "GraspPredictor", "DistanceKernel", "DGCNN",
           "farthest_point_sample", "back_project"]
