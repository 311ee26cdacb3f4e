"""The object asset: a watertight labelled mesh with colours, collision parts, mass and metadata."""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field

import numpy as np

from ..errors import CordexError
from .categories import ALIASES, CATEGORIES, Params
from .parts import part_mesh, union

GENERATOR_VERSION = 1

_NAME_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")
NAME_RULE = "use letters, digits, '_', '-' and '.' (not first); no '/'"


def name_problem(name) -> str | None:
    """Why ``name`` cannot be an object name (it is used as a file id inside output folders), or None."""
    if not isinstance(name, str) or not name:
        return "object name is empty"
    if not _NAME_RE.fullmatch(name):
        return f"object name {name!r} is not a valid id: {NAME_RULE}"
    return None


def check_object_name(name, subject: str) -> str:
    """``name`` if it is a valid object name, else a CordexError naming ``subject``."""
    problem = name_problem(name)
    if problem:
        raise CordexError(subject, problem)
    return name


def file_object_name(path: str) -> str:
    """A valid object name from a file name: other characters become '_', no leading '.'."""
    import os

    stem = os.path.splitext(os.path.basename(path))[0]
    out = re.sub(r"[^A-Za-z0-9_.-]", "_", stem).lstrip(".")
    return out or "object"


@dataclass
class ObjectAsset:
    """One object in its canonical frame (metres, Z up, +X working direction).

    ``regions`` maps a region name (``functional_*`` or ``avoid_*``) to the indices of its faces;
    ``collision`` is a list of convex pieces (vertex arrays) whose union is the object.
    """

    name: str
    category: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64, counter-clockwise seen from outside
    face_colors: np.ndarray  # (F, 3) in [0, 1]
    regions: dict[str, np.ndarray]
    collision: list[np.ndarray]
    designated_fingers: tuple[str, ...]
    mass: float = 0.0
    center_of_mass: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray = field(default_factory=lambda: np.eye(3) * 1e-5)  # about the COM, object frame
    face_part: np.ndarray | None = None  # (F,) index into part_names, -1 where unknown
    part_names: list[str] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)

    @property
    def functional_regions(self) -> list[str]:
        return sorted(r for r in self.regions if r.startswith("functional"))

    @property
    def avoid_regions(self) -> list[str]:
        return sorted(r for r in self.regions if r.startswith("avoid"))

    def region_mask(self, kind: str) -> np.ndarray:
        """Boolean per face: in any region whose name starts with ``kind`` ("functional"/"avoid")."""
        m = np.zeros(len(self.faces), bool)
        for name, idx in self.regions.items():
            if name.startswith(kind):
                m[idx] = True
        return m

    @property
    def extent(self) -> np.ndarray:
        return self.vertices.max(0) - self.vertices.min(0)

    def trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def validate(self, where: str | None = None) -> "ObjectAsset":
        """Raise CordexError unless the asset is a usable, watertight, labelled object."""
        from ..hands.model import FINGERS

        where = where or f"object '{self.name}'"
        check_object_name(self.name, where)
        v, f = np.asarray(self.vertices), np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
            raise CordexError(where, "needs at least 4 vertices of 3 coordinates")
        if not np.all(np.isfinite(v)):
            raise CordexError(where, f"{int((~np.isfinite(v)).any(1).sum())} vertices are NaN or infinite")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) < 4:
            raise CordexError(where, "needs at least 4 triangles")
        if f.min() < 0 or f.max() >= len(v):
            raise CordexError(where, "face indices out of range")
        if len(self.face_colors) != len(f):
            raise CordexError(where, "one colour per face needed")
        mesh = self.trimesh()
        if not mesh.is_watertight:
            raise CordexError(where, "mesh is not watertight (open boundary or non-manifold edges)")
        if not mesh.is_winding_consistent:
            raise CordexError(where, "inconsistent face winding")
        if mesh.volume <= 0:
            raise CordexError(where, "faces point inwards (negative volume)")
        if not self.functional_regions:
            raise CordexError(where, "no functional region (need a face subset named functional*)")
        for name, idx in self.regions.items():
            if not (name.startswith("functional") or name.startswith("avoid")):
                raise CordexError(where, f"region '{name}' must be named functional* or avoid*")
            idx = np.asarray(idx)
            if len(idx) == 0:
                raise CordexError(where, f"region '{name}' has no faces")
            if idx.min() < 0 or idx.max() >= len(f):
                raise CordexError(where, f"region '{name}' has face indices out of range")
        if not self.designated_fingers:
            raise CordexError(where, f"no designated fingers (need one or more of {', '.join(FINGERS)})")
        for fg in self.designated_fingers:
            if fg not in FINGERS:
                raise CordexError(where, f"designated finger {str(fg)!r} is not a finger name (fingers: {', '.join(FINGERS)})")
        if not self.collision:
            raise CordexError(where, "no collision geometry")
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise CordexError(where, f"bad mass {self.mass}")
        return self

    def compute_mass_properties(self, density: float):
        mesh = self.trimesh()
        mesh.density = density
        self.mass = float(mesh.mass)
        self.center_of_mass = np.asarray(mesh.center_mass, float)
        self.inertia = np.asarray(mesh.moment_inertia, float)
        return self

    def summary(self) -> dict:
        area = self.trimesh().area_faces
        return {
            "name": self.name,
            "category": self.category,
            "vertices": int(len(self.vertices)),
            "faces": int(len(self.faces)),
            "extent_m": self.extent.round(4).tolist(),
            "mass_kg": round(self.mass, 4),
            "regions": {k: {"faces": int(len(v)), "area_cm2": round(float(area[v].sum()) * 1e4, 3)} for k, v in sorted(self.regions.items())},
            "designated_fingers": list(self.designated_fingers),
            "collision_pieces": len(self.collision),
        }


def resolve_category(name: str) -> str:
    key = name.strip().lower()
    key = ALIASES.get(key, key.replace("-", "_"))
    if key not in CATEGORIES:
        raise CordexError(f"category '{name}'", f"unknown; choose one of {', '.join(CATEGORIES)}")
    return key


def object_name(category: str, seed: int, index: int) -> str:
    return f"{category}_s{seed}_{index:04d}"


def generate_object(category: str, seed: int = 0, index: int = 0) -> ObjectAsset:
    """Object ``index`` of the stream of ``category`` objects for ``seed`` (deterministic)."""
    category = resolve_category(category)
    cat = CATEGORIES[category]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(index), zlib.crc32(category.encode())]))
    P = Params(rng)
    parts = cat.generate(P)
    v, f, face_part = union(parts)
    center = 0.5 * (v.min(0) + v.max(0))
    v = v - center
    colors = np.array([p.color for p in parts], float)[face_part]
    regions: dict[str, list] = {}
    for i, p in enumerate(parts):
        if p.region:
            regions.setdefault(p.region, []).append(np.nonzero(face_part == i)[0])
    regions = {k: np.sort(np.concatenate(x)) for k, x in regions.items()}
    collision = [part_mesh(p)[0] - center for p in parts]
    asset = ObjectAsset(
        name=object_name(category, seed, index), category=category, vertices=v, faces=f, face_colors=colors,
        regions=regions, collision=collision, designated_fingers=cat.designated_fingers, face_part=face_part,
        part_names=[p.name for p in parts],
        metadata={"generator": f"cordex_warp.objects.{category}", "generator_version": GENERATOR_VERSION,
                  "seed": int(seed), "index": int(index), "params": P.values, "origin_offset": (-center).tolist(),
                  "density": cat.density},
    )
    asset.compute_mass_properties(cat.density)
    return asset.validate()
