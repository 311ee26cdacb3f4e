"""Objects: procedural generation of the nine categories, user mesh import, the asset type.

>>> from cordex_warp.objects import generate_object
>>> drill = generate_object("drill", seed=0, index=3)
>>> drill.functional_regions, drill.designated_fingers
(['functional_trigger'], ('index',))
"""

from __future__ import annotations

import json
import os

from ..errors import CordexError
from .asset import GENERATOR_VERSION, ObjectAsset, generate_object, object_name, resolve_category
from .categories import CATEGORIES, parameter_ranges
from .importer import import_mesh


def _matches(path: str, category: str, seed: int, index: int) -> bool:
    """True if ``path`` is a complete object written by this generator for (category, seed, index)."""
    from ..scenes.usd_io import get_attr, open_stage

    try:
        stage = open_stage(path)  # keep a reference: prims expire with their stage
        prim = stage.GetDefaultPrim()
        if not prim:
            return False
        meta = json.loads(get_attr(prim, "cordex:metadata", "{}"))
    except (CordexError, json.JSONDecodeError):
        return False
    return (get_attr(prim, "cordex:category") == category and meta.get("seed") == seed and meta.get("index") == index
            and meta.get("generator_version") == GENERATOR_VERSION)


def generate_batch(category: str, count: int, seed: int, out: str, start: int = 0, progress=None) -> list[dict]:
    """Write objects ``start .. start+count-1`` of a category to ``out`` as USD; resumable.

    Files that already hold the same (category, seed, index, generator version) are kept, so a
    killed run continues where it stopped. Every file is written atomically. Returns one record
    per object: ``{"path", "name", "status": "written" | "kept", **summary}``.
    """
    from ..scenes.object_usd import write_object_usd

    category = resolve_category(category)
    if count < 0:
        raise CordexError(f"--count {count}", "must be >= 0")
    os.makedirs(out, exist_ok=True)
    records = []
    for index in range(start, start + count):
        name = object_name(category, seed, index)
        path = os.path.join(out, f"{name}.usda")
        if os.path.exists(path) and _matches(path, category, seed, index):
            rec = {"path": path, "name": name, "status": "kept"}
        else:
            asset = generate_object(category, seed, index)
            write_object_usd(asset, path)
            rec = {"path": path, "status": "written", **asset.summary()}
        records.append(rec)
        if progress:
            progress(rec)
    return records


__all__ = ["CATEGORIES", "GENERATOR_VERSION", "ObjectAsset", "generate_object", "generate_batch", "import_mesh",
           "object_name", "parameter_ranges", "resolve_category"]
