"""Transfer: a demonstration's fingertip contacts carried to new objects through 2D correspondence.

For every new object (the paper's "Correspondence-Based Grasp Transfer"):

1. the demo's contacts (:mod:`cordex_warp.demo`, ingested) are projected into every demo frame in
   which they are visible;
2. the object is rendered by the Warp renderer from ``views`` viewpoints on a sphere around it;
3. each demo frame is matched against the renders whose silhouettes agree best with its object
   mask (``top_views`` of them) by a :class:`Matcher` (images and masks in, keypoints and
   confidences out);
4. each contact is carried into the render through the matches around it (a local affine fit
   of those within ``radius_px``) and back-projected with the render's depth and camera;
5. the back-projected points of each finger are clustered in 3D (DBSCAN); the ``clusters``
   largest clusters (those of at least ``min_cluster_fraction`` of the largest one's points) are its
   candidates, each weighted by the mean match confidence of its
   members, snapped to the surface with the surface normal. A finger whose points agree nowhere
   (every point noise, even at twice ``eps``: a contact seen in few frames) keeps its most
   confident single points as candidates and is listed under ``meta.unclustered``: weak evidence
   the adaptation can still use, rather than no target on that finger.

The result is a :class:`~cordex_warp.contacts.ContactSet` (``source: "transfer"``) that
``cordex adapt`` takes unchanged; a finger that gets no back-projected point at all is listed
under ``meta.missing`` (adapt refuses such a set unless told to go on without the finger).

Matchers: ``flow`` (default, OpenCV): the demo frame's object is aligned to the render's by the
similarity that maps one silhouette's moments onto the other's (both 180-degree choices tried),
then DIS optical flow between structure images (the object mask's distance transform, which
carries the outline, plus the image gradient, which carries the inner part boundaries; colours
differ between instances, so raw intensities would mislead), checked forwards and backwards. On
our flat-shaded parts keypoint detectors find few features (~20-50 SIFT keypoints on a 256 px
drill), and those few rarely correspond across instances; dense flow after silhouette alignment
uses every object pixel. ``sift``: SIFT keypoints on the same structure images, ratio test and
mutual check. Learned matchers (LoFTR through kornia) are plug-ins loaded from a local weights
file the user names (:func:`load_matcher`); nothing is downloaded.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np

from .config import Choice, setting, validate
from .errors import CordexError


class MatcherKind(Choice):
    FLOW = "flow"
    SIFT = "sift"
    LOFTR = "loftr"


class TransferMethod(Choice):
    MATCH_2D = "2d"
    ALIGN_3D = "3d"


@dataclass(kw_only=True)
class TransferConfig:
    """Settings of the transfer (``--set transfer.KEY=VALUE``)."""

    SECTION: ClassVar[str] = "transfer"
    matcher: MatcherKind = setting(MatcherKind.FLOW, choices=MatcherKind,
                                   help="2D matcher: flow (OpenCV, silhouette-aligned dense flow), sift, loftr (needs --weights)")
    weights: str | None = setting(None, cli=False, help="local weights file of a learned matcher (never downloaded)")
    method: TransferMethod = setting(TransferMethod.MATCH_2D, choices=TransferMethod, cli=False,
                                     help="2d: renders matched to the demo frames, back-projected and clustered (CorDex); "
                                          "3d: the paper's 3D-matching ablation, the demo object's points aligned to the new "
                                          "object's surface by their principal axes, each contact's nearest surface point "
                                          "(one candidate per fingertip)")
    views: int = setting(64, min=4, max=1024, help="viewpoints on a sphere the new object is rendered from")
    size: int = setting(192, min=32, max=1024, help="render width and height, pixels")
    pool_views: int = setting(12, min=1, max=256, cli=False, help="renders per demo frame whose silhouettes agree best with "
                              "its object mask: each implies a rotation of the demo object onto the new one")
    consensus_deg: float = setting(35.0, min=1.0, max=180.0, cli=False,
                                   help="degrees: renders whose implied rotation is this close to the one most frames agree on are matched")
    top_views: int = setting(3, min=1, max=64, help="renders matched per demo frame (consistent with that rotation, best silhouette first)")
    radius_px: float = setting(8.0, min=1.0, max=200.0, cli=False, help="matches within this many pixels of a contact carry it")
    min_matches: int = setting(3, min=3, max=1000, cli=False, help="matches needed around a contact to carry it")
    eps: float = setting(0.008, min=0, min_exclusive=True, help="m: DBSCAN neighbourhood of the back-projected points")
    min_samples: int = setting(2, min=1, cli=False, help="DBSCAN core-point size")
    clusters: int = setting(3, min=1, max=32, option="--k", help="candidates kept per fingertip (the largest clusters)")
    # The paper keeps the three largest clusters and discards the smaller ones as outliers. A two-point cluster
    # beside one of ten is such an outlier too (on the spray bottle: 43-48 mm off the trigger, with a mean
    # confidence as high as the trigger's, and the ones the adaptation picked: no grasp had its index on the
    # trigger). Discarding clusters under a quarter of the largest, measured over three adaptation seeds
    # (eval_grasps --grasps 8 --seed 0,1,2, default objects): Inspire 100 -> 107, Shadow 87 -> 98 of 216, the
    # Shadow's spray bottle 1 -> 11 of 24 (benchmarks/NOTES_transfer.md, "Small clusters as outliers, at three seeds")
    min_cluster_fraction: float = setting(0.25, min=0, max=1, cli=False,
                                          help="a cluster with fewer points than this fraction of the finger's largest is "
                                               "discarded as an outlier (0: keep the largest clusters whatever their size)")
    max_frames: int = setting(0, min=0, cli=False, help="use at most this many demo frames per contact (0: all visible)")
    seed: int = setting(0, min=0, help="seed (none of the defaults draw random numbers; learned matchers may)")

    def __post_init__(self):
        validate(self)


# ----------------------------------------------------------------------------------- matchers
@dataclass
class Matches:
    kpts0: np.ndarray  # (N, 2) float32 pixels (x, y) in image 0
    kpts1: np.ndarray  # (N, 2) in image 1
    confidence: np.ndarray  # (N,) in [0, 1]

    def __len__(self):
        return len(self.confidence)


class Matcher(Protocol):
    """Images (H, W, 3) uint8 and masks (H, W) bool in, keypoints and confidences out."""

    name: str

    def match(self, image0: np.ndarray, mask0: np.ndarray, image1: np.ndarray, mask1: np.ndarray) -> Matches: ...


def structure_image(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """uint8 structure of an object image: the mask's normalised distance transform (the outline)
    plus the largest gradient magnitude of the colour channels inside the mask (the parts' boundaries)."""
    import cv2

    m = mask.astype(np.uint8)
    if m.sum() == 0:
        return np.zeros(mask.shape, np.uint8)
    dt = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    dt = dt / max(float(dt.max()), 1e-6)
    img = image.astype(np.float32) / 255.0
    gx, gy = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    grad = np.sqrt(gx * gx + gy * gy).max(axis=2)  # colour edges too: parts of another hue, not only another brightness
    grad = grad / max(float(np.percentile(grad[m > 0], 99)) if (m > 0).any() else 1.0, 1e-6)
    out = np.where(m > 0, 0.6 * dt + 0.4 * np.clip(grad, 0, 1), 0.0)
    return (np.clip(out, 0, 1) * 255).astype(np.uint8)


def _moments(mask: np.ndarray):
    ys, xs = np.nonzero(mask)
    c = np.array([xs.mean(), ys.mean()])
    X = np.stack([xs, ys], 1) - c
    ev, evec = np.linalg.eigh(X.T @ X / len(X))
    return c, np.sqrt(len(xs)), np.arctan2(evec[1, 1], evec[0, 1])


def silhouette_alignments(mask0: np.ndarray, mask1: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """[(IoU, A (2, 3))]: the similarity transforms mapping mask0's moments onto mask1's (both
    180-degree choices of the principal axis), with the IoU of the warped mask, best first."""
    import cv2

    if mask0.sum() < 10 or mask1.sum() < 10:
        return []
    c0, s0, a0 = _moments(mask0)
    c1, s1, a1 = _moments(mask1)
    out = []
    for flip in (0.0, np.pi):
        ang, sc = a1 - a0 + flip, s1 / s0
        R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]]) * sc
        A = np.hstack([R, (c1 - R @ c0)[:, None]])
        w = cv2.warpAffine(mask0.astype(np.uint8), A, mask1.shape[::-1], flags=cv2.INTER_NEAREST) > 0
        out.append((float((w & mask1).sum() / max((w | mask1).sum(), 1)), A))
    return sorted(out, key=lambda x: -x[0])


class FlowMatcher:
    """Silhouette alignment, then dense DIS optical flow on structure images, checked both ways."""

    name = "flow"

    def __init__(self, step: int = 2, fb_tolerance: float = 2.0):
        import cv2

        self.step, self.fb_tolerance = step, fb_tolerance
        self.dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)

    def match(self, image0, mask0, image1, mask1) -> Matches:
        import cv2

        al = silhouette_alignments(mask0, mask1)
        empty = Matches(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
        if not al:
            return empty
        iou, A = al[0]
        H, W = mask1.shape
        s0 = cv2.warpAffine(structure_image(image0, mask0), A, (W, H))
        s1 = structure_image(image1, mask1)
        fwd = self.dis.calc(s0, s1, None)
        bwd = self.dis.calc(s1, s0, None)
        m0 = cv2.warpAffine(mask0.astype(np.uint8), A, (W, H), flags=cv2.INTER_NEAREST) > 0
        ys, xs = np.mgrid[0:H:self.step, 0:W:self.step]
        ys, xs = ys.ravel(), xs.ravel()
        keep = m0[ys, xs]
        xs, ys = xs[keep], ys[keep]
        p = np.stack([xs, ys], 1).astype(np.float32) + 0.5
        q = p + fwd[ys, xs]
        qi = np.clip(q.astype(int), 0, [W - 1, H - 1])
        back = q + bwd[qi[:, 1], qi[:, 0]]
        err = np.linalg.norm(back - p, axis=1)
        ok = (err < self.fb_tolerance) & mask1[qi[:, 1], qi[:, 0]]
        Ainv = cv2.invertAffineTransform(A)
        p0 = p[ok] @ Ainv[:, :2].T + Ainv[:, 2]
        conf = iou * np.exp(-err[ok] / self.fb_tolerance)
        return Matches(p0.astype(np.float32), q[ok].astype(np.float32), conf.astype(np.float32))


class SiftMatcher:
    """SIFT keypoints on structure images, Lowe's ratio test and a mutual check."""

    name = "sift"

    def __init__(self, features: int = 2000, ratio: float = 0.85):
        import cv2

        self.sift, self.ratio = cv2.SIFT_create(nfeatures=features), ratio
        self.bf = cv2.BFMatcher(cv2.NORM_L2)

    def match(self, image0, mask0, image1, mask1) -> Matches:
        s0, s1 = structure_image(image0, mask0), structure_image(image1, mask1)
        k0, d0 = self.sift.detectAndCompute(s0, mask0.astype(np.uint8))
        k1, d1 = self.sift.detectAndCompute(s1, mask1.astype(np.uint8))
        if d0 is None or d1 is None or len(k0) < 2 or len(k1) < 2:
            return Matches(np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
        fw = self.bf.knnMatch(d0, d1, k=2)
        bw = {m[0].queryIdx: m[0].trainIdx for m in self.bf.knnMatch(d1, d0, k=1) if m}
        good = [m[0] for m in fw if len(m) == 2 and m[0].distance < self.ratio * m[1].distance and bw.get(m[0].trainIdx) == m[0].queryIdx]
        p0 = np.float32([k0[m.queryIdx].pt for m in good]).reshape(-1, 2)
        p1 = np.float32([k1[m.trainIdx].pt for m in good]).reshape(-1, 2)
        conf = np.float32([1.0 - m.distance / max(fw[i][1].distance, 1e-6) for i, m in enumerate(good)]) if good else np.zeros(0, np.float32)
        return Matches(p0, p1, np.clip(conf, 0, 1))


class LoftrMatcher:
    """kornia's LoFTR with weights from a local file (a state dict); nothing is downloaded."""

    name = "loftr"

    def __init__(self, weights: str | None, device: str = "cpu", random_weights: bool = False, seed: int = 0):
        try:
            import kornia.feature as KF
            import torch
        except ImportError:
            raise CordexError("--set transfer.matcher=loftr", "needs kornia: pip install kornia") from None
        torch.manual_seed(seed)
        self.torch = torch
        self.net = KF.LoFTR(pretrained=None)
        if not random_weights:
            if not weights or not os.path.isfile(weights):
                raise CordexError(f"--set transfer.weights={weights}", "a learned matcher needs a local weights file (never downloaded)")
            try:
                sd = torch.load(weights, map_location="cpu", weights_only=True)
                sd = sd.get("state_dict", sd)
                self.net.load_state_dict(sd)
            except Exception as e:  # torch raises many types for a foreign file
                raise CordexError(weights, f"not LoFTR weights ({str(e).splitlines()[0][:160]})") from None
        self.net.eval().to(device)
        self.device = device

    def match(self, image0, mask0, image1, mask1) -> Matches:
        import cv2

        t = self.torch

        def prep(img):
            g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
            H, W = g.shape
            g = cv2.resize(g, (W // 8 * 8, H // 8 * 8))
            return t.from_numpy(g)[None, None].to(self.device), (W / g.shape[1], H / g.shape[0])

        a, sa = prep(image0)
        b, sb = prep(image1)
        with t.no_grad():
            out = self.net({"image0": a, "image1": b})
        k0 = out["keypoints0"].cpu().numpy() * np.array(sa)
        k1 = out["keypoints1"].cpu().numpy() * np.array(sb)
        c = out["confidence"].cpu().numpy()
        inside = mask0[np.clip(k0[:, 1].astype(int), 0, mask0.shape[0] - 1), np.clip(k0[:, 0].astype(int), 0, mask0.shape[1] - 1)] & \
            mask1[np.clip(k1[:, 1].astype(int), 0, mask1.shape[0] - 1), np.clip(k1[:, 0].astype(int), 0, mask1.shape[1] - 1)]
        return Matches(k0[inside].astype(np.float32), k1[inside].astype(np.float32), c[inside].astype(np.float32))


def load_matcher(cfg: TransferConfig, device: str = "cpu") -> Matcher:
    if cfg.matcher == MatcherKind.FLOW:
        return FlowMatcher()
    if cfg.matcher == MatcherKind.SIFT:
        return SiftMatcher()
    return LoftrMatcher(cfg.weights, device)


# ----------------------------------------------------------------------------------- transfer
def carry(u: np.ndarray, m: Matches, radius: float, min_matches: int):
    """(u' (2,), confidence) of pixel ``u`` carried through the matches within ``radius`` of it by a
    weighted affine fit (a translation with too few for an affine), or None."""
    if len(m) == 0:
        return None
    d = np.linalg.norm(m.kpts0 - u, axis=1)
    near = np.nonzero(d <= radius)[0]
    if len(near) < min_matches:
        return None
    w = m.confidence[near] * np.exp(-(d[near] / radius) ** 2)
    if w.sum() <= 0:
        return None
    X = np.hstack([m.kpts0[near] - u, np.ones((len(near), 1))])
    Y = m.kpts1[near]
    Wm = np.sqrt(w)[:, None]
    sol, *_ = np.linalg.lstsq(X * Wm, Y * Wm, rcond=None)
    return sol[2], float(m.confidence[near].mean())


def _rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _angle(Ra, Rb) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1.0, 1.0))))


def _ncc(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    if m.sum() < 10:
        return 0.0
    x, y = a[m].astype(np.float64), b[m].astype(np.float64)
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / max(np.sqrt((x * x).sum() * (y * y).sum()), 1e-9))


def select_views(demo, ingested, frames, vb, masks1, cfg: TransferConfig, rgb1=None) -> dict:
    """{frame: [render views]}: per demo frame, the renders to match. Each frame's ``pool_views``
    renders of best agreement (silhouette IoU after the moment alignment, times how well the
    aligned structure images correlate), both in-plane turns of each, imply a rotation of the demo
    object onto the new one (target camera, the in-plane turn, demo camera); the rotation most
    frames agree on (within ``consensus_deg``) picks, per frame, the renders consistent with it,
    best first. Silhouettes alone confuse a view with its mirror image across the object (the same
    outline seen from behind); the inner structure and the demo's known cameras, tying the frames
    together, tell them apart."""
    import cv2

    from .transforms import quat_to_mat

    H, W = masks1.shape[1:]
    s1 = [structure_image(rgb1[v], masks1[v]) for v in range(len(vb))] if rgb1 is not None else None
    hyps = []  # (frame, view, score, R)
    for t in frames:
        m0 = demo.mask[t] > 0
        if m0.sum() < 10:
            continue
        Rd = quat_to_mat(ingested.cam_pose[t, 3:] / np.linalg.norm(ingested.cam_pose[t, 3:]))
        s0 = structure_image(demo.rgb[t], m0) if s1 is not None else None
        cands = []
        for v in range(len(vb)):
            for iou, A in silhouette_alignments(m0, masks1[v]):
                score = iou
                if s1 is not None:
                    w = cv2.warpAffine(s0, A, (W, H))
                    score = iou * (0.5 + 0.5 * max(_ncc(w, s1[v], masks1[v]), 0.0))
                cands.append((score, v, A))
        cands.sort(key=lambda x: -x[0])
        for iou, v, A in cands[:2 * cfg.pool_views]:
            theta = float(np.arctan2(A[1, 0], A[0, 0]))
            Rt = quat_to_mat(vb.cam_pose[v, 3:])
            hyps.append((t, v, iou, Rt @ _rz(theta) @ Rd.T))
    if not hyps:
        return {}
    best, best_score = None, -1.0
    for _, _, _, Rh in hyps:
        per_frame: dict = {}
        for t, _, iou, R in hyps:
            if _angle(R, Rh) < cfg.consensus_deg:
                per_frame[t] = max(per_frame.get(t, 0.0), iou)
        score = sum(per_frame.values())
        if score > best_score:
            best, best_score = Rh, score
    out: dict = {}
    for t, v, _score, R in sorted(hyps, key=lambda h: -h[2]):
        if _angle(R, best) < cfg.consensus_deg and v not in out.setdefault(t, []) and len(out[t]) < cfg.top_views:
            out[t].append(v)
    return {t: vs for t, vs in out.items() if vs}


@dataclass
class TransferResult:
    contacts: object  # ContactSet
    points: dict  # finger -> (M, 3) back-projected points (object frame)
    confidence: dict  # finger -> (M,)
    missing: list
    seconds: dict
    unclustered: list = field(default_factory=list)  # fingers whose candidates are single points


def _render_sphere(asset, cfg: TransferConfig, device):
    """Renders of ``asset`` (at the origin) from ``cfg.views`` viewpoints on a sphere framing it."""
    from .render import Renderer, ViewBatch, fibonacci_sphere, intrinsics_from_fov, look_at

    radius = float(np.linalg.norm(asset.vertices - 0.5 * (asset.vertices.min(0) + asset.vertices.max(0)), axis=1).max())
    centre = 0.5 * (asset.vertices.min(0) + asset.vertices.max(0))
    dist = 1.15 * radius / np.sin(np.deg2rad(22.5))
    eyes = centre + fibonacci_sphere(cfg.views) * dist
    V = len(eyes)
    K = np.tile(intrinsics_from_fov(cfg.size, cfg.size, 45.0), (V, 1))
    vb = ViewBatch(cfg.size, cfg.size, K, np.stack([look_at(e, centre) for e in eyes]),
                   [[(0, np.array([0, 0, 0, 1.0, 0, 0, 0]))] for _ in range(V)])
    d = eyes - centre
    vb.light_dir = (d / np.linalg.norm(d, axis=1, keepdims=True) + np.array([0.0, 0.0, 0.6]))
    vb.light_dir /= np.linalg.norm(vb.light_dir, axis=1, keepdims=True)
    vb.ambient = np.full(V, 0.35)
    vb.background = np.zeros((V, 3))
    vb.background_noise = np.zeros(V)
    out = Renderer([asset], device).render(vb)
    return vb, {k: out[k].numpy() for k in ("rgb", "depth", "mask")}


def _backproject(u, depth, k, cam):
    from .transforms import quat_to_mat

    x, y = int(np.floor(u[0])), int(np.floor(u[1]))
    H, W = depth.shape
    if not (0 <= x < W and 0 <= y < H) or depth[y, x] <= 0:
        return None
    pc = depth[y, x] * np.array([(x + 0.5 - k[2]) / k[0], (y + 0.5 - k[3]) / k[1], 1.0])
    return quat_to_mat(cam[3:]) @ pc + cam[:3]


def _project(p, k, cam):
    from .transforms import quat_to_mat

    pc = quat_to_mat(cam[3:] / np.linalg.norm(cam[3:])).T @ (p - cam[:3])
    return np.array([pc[0] / pc[2] * k[0] + k[2], pc[1] / pc[2] * k[1] + k[3]])


def cluster_points(P: np.ndarray, C: np.ndarray, cfg: TransferConfig) -> tuple[list[np.ndarray], bool]:
    """A finger's candidates from its back-projected points ``P`` (M, 3) with confidences ``C`` (M,):
    the member indices of the ``clusters`` largest DBSCAN clusters (ties: the first found) of at least
    ``min_cluster_fraction`` of the largest one's points, at ``eps`` and, if no cluster forms, at twice ``eps``
    (a contact seen in few frames has few points); if still none forms, the most confident single points
    (the second value is then True)."""
    from sklearn.cluster import DBSCAN

    for eps in (cfg.eps, 2 * cfg.eps):
        labels = DBSCAN(eps=eps, min_samples=min(cfg.min_samples, len(P))).fit(P).labels_
        ids, counts = np.unique(labels[labels >= 0], return_counts=True)
        if len(ids):
            order = np.lexsort((ids, -counts))[:cfg.clusters]
            keep = order[counts[order] >= cfg.min_cluster_fraction * counts.max()]
            return [np.nonzero(labels == i)[0] for i in ids[keep]], False
    return [np.array([i]) for i in np.argsort(-np.asarray(C), kind="stable")[:cfg.clusters]], True


def transfer_to_object(demo, ingested, asset, cfg: TransferConfig | None = None, device=None, matcher: Matcher | None = None,
                       object_path: str | None = None) -> TransferResult:
    """Contacts of an ingested demo on ``asset`` (its own frame), see the module docstring."""
    import trimesh

    from .contacts import ContactSet
    from .render import rgb_uint8
    from .warp_setup import init_warp

    cfg = cfg or TransferConfig()
    if cfg.method == TransferMethod.ALIGN_3D:
        return align_3d(demo, ingested, asset, cfg, object_path)
    device = init_warp(device)
    matcher = matcher or load_matcher(cfg, "cpu")
    t0 = time.perf_counter()
    vb, ren = _render_sphere(asset, cfg, device)
    t_render = time.perf_counter() - t0
    masks1 = ren["mask"] > 0
    rgb1 = rgb_uint8(ren["rgb"])
    frames = sorted({t for c in ingested.contacts.values() for t in c["frames"]})
    if cfg.max_frames:
        frames = frames[:: max(1, int(np.ceil(len(frames) / cfg.max_frames)))]
    pts = {f: [] for f in ingested.contacts}
    conf = {f: [] for f in ingested.contacts}
    t1 = time.perf_counter()
    chosen = select_views(demo, ingested, frames, vb, masks1, cfg, rgb1)
    for t in frames:
        m0 = demo.mask[t] > 0
        here = {f: _project(c["position"], demo.intrinsics[t], ingested.cam_pose[t]) for f, c in ingested.contacts.items()
                if t in c["frames"]}
        for v in chosen.get(t, []):
            m = matcher.match(demo.rgb[t], m0, rgb1[v], masks1[v])
            for f, u in here.items():
                c = carry(u, m, cfg.radius_px, cfg.min_matches)
                if c is None:
                    continue
                p = _backproject(c[0], ren["depth"][v], vb.intrinsics[v], vb.cam_pose[v])
                if p is not None:
                    pts[f].append(p)
                    conf[f].append(c[1])
    t_match = time.perf_counter() - t1
    mesh = trimesh.Trimesh(asset.vertices, asset.faces, process=False)
    fingers, missing, unclustered = {}, [], []
    for f in ingested.contacts:
        P = np.array(pts[f]).reshape(-1, 3)
        C = np.array(conf[f])
        if len(P) == 0:
            missing.append(f)
            continue
        groups, single = cluster_points(P, C, cfg)
        if single:
            unclustered.append(f)
        centres = np.array([P[g].mean(0) for g in groups])
        on, _, tri = trimesh.proximity.closest_point(mesh, centres)
        nrm = mesh.face_normals[tri]
        fingers[f] = {"position": on, "normal": nrm / np.linalg.norm(nrm, axis=1, keepdims=True),
                      "confidence": np.array([max(float(C[g].mean()), 1e-3) for g in groups]),
                      "members": [len(g) for g in groups]}
    if not fingers:
        raise CordexError(f"object '{asset.name}'", "no fingertip of the demo found a correspondence on it")
    cs = ContactSet(asset.name, {f: {k: c[k] for k in ("position", "normal", "confidence")} for f, c in fingers.items()},
                    object_path, "transfer",
                    {"matcher": matcher.name, "demo": os.path.abspath(demo.folder), "k": cfg.clusters,
                     "min_cluster_fraction": cfg.min_cluster_fraction, "missing": missing,
                     "unclustered": unclustered, "members": {f: c["members"] for f, c in fingers.items()}})
    return TransferResult(cs.validate(f"object '{asset.name}'", asset), {f: np.array(p).reshape(-1, 3) for f, p in pts.items()},
                          {f: np.array(c) for f, c in conf.items()}, missing,
                          {"render_s": round(t_render, 3), "match_s": round(t_match, 3),
                           "total_s": round(time.perf_counter() - t0, 3)}, unclustered)


def principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(centroid, axes (3, 3) as columns, RMS radius) of a point cloud: principal axes, each signed so
    that the third moment along it is positive (a right-handed frame), for aligning two clouds."""
    c = points.mean(0)
    X = points - c
    _, _, vt = np.linalg.svd(X, full_matrices=False)
    axes = vt.T * np.where(((X @ vt.T) ** 3).mean(0) < 0, -1.0, 1.0)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return c, axes, float(np.sqrt((X ** 2).sum(1).mean()))


def align_3d(demo, ingested, asset, cfg: TransferConfig | None = None, object_path: str | None = None,
             samples: int = 4000) -> TransferResult:
    """The 3D-matching ablation (``transfer.method=3d``): the demo object's reconstructed points
    (metres, the ingested scale) and the new object's surface samples are each put in their
    principal frame (:func:`principal_frame`, scaled by the RMS radius); every demo contact is
    carried through that alignment and snapped to the nearest surface point: one candidate per
    fingertip, confidence 1. No rendering and no images: what matching the two shapes in 3D gives."""
    import trimesh

    from .contacts import ContactSet
    from .geometry import surface_samples

    cfg = cfg or TransferConfig()
    t0 = time.perf_counter()
    tp, _ = surface_samples(asset.vertices, asset.faces, samples, seed=cfg.seed)[:2]
    cs_, bs, rs = principal_frame(np.asarray(demo.points, np.float64) * ingested.scale)
    ct, bt, rt = principal_frame(tp)
    mesh = trimesh.Trimesh(asset.vertices, asset.faces, process=False)
    fingers, pts = {}, {}
    for f, c in ingested.contacts.items():
        p = ct + bt @ (bs.T @ (np.asarray(c["position"], np.float64) - cs_)) * (rt / rs)
        on, _, tri = trimesh.proximity.closest_point(mesh, p[None])
        nrm = mesh.face_normals[tri]
        fingers[f] = {"position": on, "normal": nrm / np.linalg.norm(nrm, axis=1, keepdims=True), "confidence": np.ones(1)}
        pts[f] = on
    cs = ContactSet(asset.name, fingers, object_path, "transfer", {"method": "3d", "demo": os.path.abspath(demo.folder), "k": 1,
                                                                   "missing": [], "unclustered": [], "members": {f: [1] for f in fingers}})
    dt = round(time.perf_counter() - t0, 3)
    return TransferResult(cs.validate(f"object '{asset.name}'", asset), pts, {f: np.ones(1) for f in fingers}, [],
                          {"render_s": 0.0, "match_s": dt, "total_s": dt})


__all__ = ["TransferConfig", "TransferMethod", "MatcherKind", "align_3d", "principal_frame",
           "Matcher", "Matches", "FlowMatcher", "SiftMatcher", "LoftrMatcher", "load_matcher",
           "transfer_to_object", "carry", "structure_image", "silhouette_alignments"]


# ----------------------------------------------------------------------------------- the stage
DEMO_FILES = ("demo.json", "frames.npz", "object.npz", "hand.npz", "ingested.json")


def transfer_shard(ctx, shard, settings) -> dict:
    """Shard function of the transfer stage: the demo's contacts on one object, as a contacts file.

    ``args``: ``demo`` (the demo folder, relative), ``object`` (USD, relative), ``object_id``, ``output``."""
    import dataclasses

    from .config import from_dict
    from .demo import Demo, IngestedDemo
    from .scenes.object_usd import read_object_usd

    a = shard.args
    cfg = from_dict(TransferConfig, settings["transfer"], "transfer settings")
    if a.get("weights"):  # a learned matcher's weights: an input file, hashed like the others
        cfg = dataclasses.replace(cfg, weights=ctx.path(a["weights"]))
    folder = ctx.path(a["demo"])
    demo, ing = Demo.load(folder), IngestedDemo.load(folder)
    asset = read_object_usd(ctx.path(a["object"]))
    if asset.name != a["object_id"]:
        raise CordexError(ctx.path(a["object"]), f"holds object '{asset.name}', not '{a['object_id']}'")
    res = transfer_to_object(demo, ing, asset, cfg, ctx.device, object_path=ctx.path(a["object"]))
    out = ctx.path(a["output"])
    res.contacts.meta["demo"] = os.path.relpath(folder, os.path.dirname(out))
    res.contacts.save(out)
    return {"object": asset.name, "fingers": {f: len(c["confidence"]) for f, c in res.contacts.fingers.items()},
            "missing": res.missing, "unclustered": res.unclustered, **res.seconds}


def transfer_job(cfg: TransferConfig, demo_of, objects: list[dict], out_of, root: str = ".") -> "StageJob":  # noqa: F821
    """One shard per object (``id``, ``object``, ``category``: relative paths); ``demo_of(category)``
    the demo folder, ``out_of(id)`` the contacts file, both relative to the root. A learned
    matcher's weights file is an input of every shard (its path relative to ``root``), not a setting."""
    from .config import to_dict
    from .jobs import Shard, StageJob

    weights = os.path.relpath(os.path.abspath(cfg.weights), os.path.abspath(root)) if cfg.weights else None
    shards = []
    for o in objects:
        demo = demo_of(o.get("category"))
        args = {"demo": demo, "object": o["object"], "object_id": o["id"], "output": out_of(o["id"]), "weights": weights}
        inputs = [o["object"]] + [os.path.join(demo, f) for f in DEMO_FILES] + ([weights] if weights else [])
        shards.append(Shard(key=o["id"], args=args, inputs=tuple(inputs), outputs=(args["output"],),
                            gpu=1 / 16))  # a few renders, then CPU matching: many share a GPU
    settings = dict(to_dict(cfg), weights=None)
    return StageJob(name="transfer", settings={"transfer": settings}, shards=tuple(shards), fn=transfer_shard, unit="objects",
                    defaults={"transfer": dict(to_dict(TransferConfig()), weights=None)})


def transfer_files(demo_folder: str, object_paths: list[str], out: str, cfg: TransferConfig | None = None, device=None,
                   executor=None, progress=None, restart: bool = False) -> dict:
    """Transfer a demo's contacts to every object (USD files) into the folder ``out`` (one
    ``<object id>.json`` each); resumable (``out/job.json``). Ingests the demo first if needed."""
    from .demo import ingest
    from .jobs import Ledger, removed_if_nothing_done, run_stage
    from .scenes.object_usd import read_object_usd
    from .warp_setup import init_warp

    cfg = cfg or TransferConfig()
    device = init_warp(device)
    for p in object_paths:
        if not os.path.isfile(p):
            raise CordexError(p, "no such file")
    if not os.path.isfile(os.path.join(demo_folder, "ingested.json")):
        ingest(demo_folder)
    else:
        from .demo import Demo, IngestedDemo

        Demo.load(demo_folder), IngestedDemo.load(demo_folder)  # checked before any work
    load_matcher(cfg)  # a learned matcher's weights are checked before any work
    ids = [read_object_usd(p).name for p in object_paths]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise CordexError("--object", f"object '{dup[0]}' is given twice")
    led = Ledger.read(out, "job.json", "cordex-transfer-job", 1, "transfer job")
    t0 = time.time()
    with removed_if_nothing_done(led), led.lock():
        if restart:
            led.forget("transfer")
        rel = lambda p: os.path.relpath(os.path.abspath(p), led.root)  # noqa: E731
        objs = [{"id": i, "object": rel(p)} for i, p in zip(ids, object_paths)]
        job = transfer_job(cfg, lambda c: rel(demo_folder), objs, lambda i: f"{i}.json", led.root)
        res = run_stage(led, job, executor, device, progress, redo_hint="rerun with --restart, or pick another --out")
    seconds = time.time() - t0
    return {"out": out, "objects": [{"id": s.key, "contacts": os.path.join(out, s.outputs[0]), **res.summaries[s.key]} for s in job.shards],
            "transferred": res.ran, "kept": res.reused, "seconds": round(seconds, 2), "device": str(device),
            "objects_per_s": round(res.ran / res.seconds, 3) if res.seconds > 0 else None, "matcher": cfg.matcher.value}
