"""Contact sets: per fingertip, up to K candidate contact points on an object (object frame).

File format (JSON, ``"format": "cordex-contacts"``, ``"version": 1``)::

    {
      "format": "cordex-contacts", "version": 1,
      "object": "drill_s0_0000.usda",      # path relative to this file (or absolute)
      "object_name": "drill_s0_0000",
      "frame": "object",                    # positions in the object's canonical frame, metres
      "source": "regions",                  # "regions" (from labels), "transfer", "user", ...
      "fingers": {
        "index": [{"position": [x, y, z], "normal": [nx, ny, nz], "confidence": 0.5}, ...]
      }
    }

Fingers not listed have no prior target: the optimiser only asks them for stable contact.
Normals are outward unit surface normals; confidences are positive and need not sum to 1.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .config import Choice, setting, validate
from .errors import CordexError, read_versioned_json
from .hands.model import FINGERS

FORMAT, VERSION = "cordex-contacts", 1
MAX_SURFACE_DISTANCE = 0.005  # metres: candidates farther than this from the surface are rejected
FINGER_SPACING = 0.022  # metres: adjacent fingertips of a human-sized hand (Shadow 0.022, Inspire ~0.02)


class ContactSource(Choice):
    DEMO = "demo"  # transferred from the category's demonstration (cordex_warp.transfer)
    REGIONS = "regions"  # from the object's labelled functional regions (an oracle)


@dataclass(kw_only=True)
class ContactsConfig:
    """Settings of the contacts stage (``--set contacts.KEY=VALUE``)."""

    SECTION: ClassVar[str] = "contacts"
    source: ContactSource = setting(ContactSource.DEMO, choices=ContactSource, cli=False,
                                    help="where a run's candidates come from: demo (transferred from the category's "
                                         "demonstration, all five fingers) or regions (the labelled functional regions, an oracle)")
    k: int = setting(3, min=1, max=32, help="candidates per finger")
    samples: int = setting(600, min=8, max=100000, cli=False, help="surface samples of the region that are clustered")
    spacing: float = setting(FINGER_SPACING, min=0, min_exclusive=True, cli=False,
                             help="m: widest band per finger when fingers share a region")
    seed: int = setting(0, min=0, help="random seed of the samples and the clustering")

    def __post_init__(self):
        validate(self)


@dataclass
class ContactSet:
    object_name: str
    fingers: dict[str, dict]  # finger -> {"position": (K,3), "normal": (K,3), "confidence": (K,)}
    object_path: str | None = None
    source: str = "user"
    meta: dict = field(default_factory=dict)

    @property
    def max_candidates(self) -> int:
        return max((len(v["confidence"]) for v in self.fingers.values()), default=0)

    def validate(self, where: str, asset=None) -> "ContactSet":
        if not self.fingers:
            raise CordexError(where, "contact set lists no fingers")
        for f, c in self.fingers.items():
            if f not in FINGERS:
                raise CordexError(where, f"unknown finger '{f}' (use {', '.join(FINGERS)})")
            pos, nrm, conf = (np.asarray(c[k], np.float64) for k in ("position", "normal", "confidence"))
            k = len(conf)
            if k == 0 or pos.shape != (k, 3) or nrm.shape != (k, 3):
                raise CordexError(f"{where} finger '{f}'", "needs K >= 1 candidates with position, normal, confidence")
            if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(nrm)) and np.all(np.isfinite(conf))):
                raise CordexError(f"{where} finger '{f}'", "NaN or infinite values")
            if np.any(conf <= 0):
                raise CordexError(f"{where} finger '{f}'", "confidences must be positive")
            if np.any(np.abs(np.linalg.norm(nrm, axis=1) - 1) > 1e-3):
                raise CordexError(f"{where} finger '{f}'", "normals must be unit vectors")
            if asset is not None:
                import trimesh

                _, dist, _ = trimesh.proximity.closest_point(asset.trimesh(), pos)
                if np.any(dist > MAX_SURFACE_DISTANCE):
                    raise CordexError(f"{where} finger '{f}'", f"candidate {int(np.argmax(dist))} is {dist.max() * 1000:.1f} mm "
                                      f"from the surface of '{asset.name}' (limit {MAX_SURFACE_DISTANCE * 1000:.0f} mm)")
        return self

    def check_object(self, names, where: str) -> "ContactSet":
        """Refuse a contact set made for another object than ``names`` (one name or several: the objects
        it is used with); a set that names no object is taken as it is."""
        names = [names] if isinstance(names, str) else list(names)
        if self.object_name and names and self.object_name not in names:
            shown = "', '".join(names)
            raise CordexError(where, f"contacts are for object '{self.object_name}', not '{shown}'")
        return self

    def to_json(self, path: str) -> dict:
        d = {"format": FORMAT, "version": VERSION, "object_name": self.object_name, "frame": "object", "source": self.source,
             "fingers": {f: [{"position": np.asarray(c["position"])[i].tolist(), "normal": np.asarray(c["normal"])[i].tolist(),
                              "confidence": float(np.asarray(c["confidence"])[i])} for i in range(len(c["confidence"]))]
                         for f, c in self.fingers.items()}, **({"meta": self.meta} if self.meta else {})}
        if self.object_path:
            d["object"] = os.path.relpath(os.path.abspath(self.object_path), os.path.dirname(os.path.abspath(path)))
        return d

    def save(self, path: str):
        from .npz_io import write_text_atomic

        write_text_atomic(path, json.dumps(self.to_json(path), indent=1))

    @staticmethod
    def load(path: str) -> "ContactSet":
        d = read_versioned_json(path, FORMAT, VERSION, "contacts file")
        if d.get("frame", "object") != "object":
            raise CordexError(path, f"frame '{d.get('frame')}' is not supported: candidates must be in the object's frame (\"frame\": \"object\")")
        fingers = {}
        for f, cands in (d.get("fingers") or {}).items():
            try:
                fingers[f] = {"position": np.array([c["position"] for c in cands], np.float64).reshape(-1, 3),
                              "normal": np.array([c["normal"] for c in cands], np.float64).reshape(-1, 3),
                              "confidence": np.array([c.get("confidence", 1.0) for c in cands], np.float64)}
            except (KeyError, TypeError, ValueError):
                raise CordexError(f"{path} finger '{f}'", "each candidate needs position [3], normal [3], confidence") from None
        obj = d.get("object")
        if obj and not os.path.isabs(obj):
            obj = os.path.join(os.path.dirname(os.path.abspath(path)), obj)
        return ContactSet(str(d.get("object_name", "")), fingers, obj, str(d.get("source", "user")), d.get("meta", {})).validate(path)



def from_regions(asset, object_path: str | None = None, k: int = 3, fingers=None, seed: int = 0, samples: int = 600,
                 spacing: float = FINGER_SPACING) -> ContactSet:
    """Candidates for the designated fingers from the object's functional region(s).

    Each designated finger gets ``k`` candidates. When several fingers share the region, it is
    sampled and cut along its longest axis into adjacent bands, one per non-thumb finger in hand
    order from the upper/front end, each as wide as the region allows up to ``spacing`` (fingers
    of a hand lie side by side, not spread over a long grip); a thumb sharing the region takes
    the first finger's band, so that it can oppose it across the part. Each band is clustered into
    ``k`` parts; a candidate is the surface sample nearest its cluster centre, weighted by the
    cluster's share of the band. A finger alone on its region gets the whole region.
    """
    from scipy.cluster.vq import kmeans2

    from .geometry import surface_samples

    fingers = list(fingers or asset.designated_fingers)
    if not fingers:
        raise CordexError(f"object '{asset.name}'", "has no designated fingers")
    mask = asset.region_mask("functional")
    if not mask.any():
        raise CordexError(f"object '{asset.name}'", "has no functional region")
    pts, nrm, _ = surface_samples(asset.vertices, asset.faces, samples, seed, face_mask=mask)
    order = [f for f in FINGERS if f in fingers]
    rows = [f for f in order if f != "thumb"] or order
    if len(order) > 1:
        c = pts - pts.mean(0)
        axis = np.linalg.svd(c, full_matrices=False)[2][0]
        if axis @ np.array([0.3, 0.0, 1.0]) < 0:  # orient towards up/front
            axis = -axis
        t = c @ axis
        top = np.quantile(t, 0.98)  # robust to a few outlying samples
        w = min((top - t.min()) / len(rows), spacing)
        band_of = {f: (t <= top - i * w) & (t >= top - (i + 1) * w) for i, f in enumerate(rows)}
        band_of[rows[0]] |= t > top  # the samples above the robust top
        if "thumb" in order and rows[0] != "thumb":
            band_of["thumb"] = band_of[rows[0]]
        bands = [band_of[f] if band_of[f].sum() >= k else np.ones(len(pts), bool) for f in order]
    else:
        bands = [np.ones(len(pts), bool)]
    out = {}
    rng_seed = seed
    for f, band in zip(order, bands):
        bp, bn = pts[band], nrm[band]
        kk = min(k, len(bp))
        centres, labels = kmeans2(bp, kk, seed=rng_seed, minit="++")
        rng_seed += 1
        pos, nn, conf = [], [], []
        for j in range(kk):
            members = np.nonzero(labels == j)[0]
            if len(members) == 0:
                continue
            i = members[np.argmin(np.linalg.norm(bp[members] - centres[j], axis=1))]
            pos.append(bp[i])
            nn.append(bn[i] / np.linalg.norm(bn[i]))
            conf.append(len(members) / len(bp))
        out[f] = {"position": np.array(pos), "normal": np.array(nn), "confidence": np.array(conf)}
    return ContactSet(asset.name, out, object_path, "regions", {"k": k, "seed": seed}).validate(f"object '{asset.name}'", asset)
