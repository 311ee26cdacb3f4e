"""Objects: procedural generation of the nine categories, user mesh import, the asset type.

>>> from cordex_warp.objects import generate_object
>>> drill = generate_object("drill", seed=0, index=3)
>>> drill.functional_regions, drill.designated_fingers
(['functional_trigger'], ('index',))
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import ClassVar

from ..config import Choice, setting, validate
from ..errors import CordexError
from .asset import GENERATOR_VERSION, ObjectAsset, generate_object, object_name, resolve_category
from .categories import CATEGORIES, parameter_ranges
from .importer import import_mesh

Category = Choice("Category", [(c.upper(), c) for c in CATEGORIES])


@dataclass(kw_only=True)
class ObjectsConfig:
    """What the objects stage generates (``--set objects.KEY=VALUE``): ``count`` objects of each
    category, the stream of ``seed`` from index ``start``; one shard per object."""

    SECTION: ClassVar[str] = "objects"
    categories: tuple = setting(tuple(CATEGORIES), items=Category, cli=False, help="categories to generate")
    count: int = setting(2, min=0, max=100000, help="objects per category")
    seed: int = setting(0, min=0, help="seed of the generator's stream")
    start: int = setting(0, min=0, help="index of the first object of the seed's stream")

    def __post_init__(self):
        if isinstance(self.categories, str):
            self.categories = tuple(c for c in self.categories.split(",") if c.strip())
        self.categories = tuple(dict.fromkeys(resolve_category(c) for c in self.categories))
        validate(self)
        if not self.categories:
            raise CordexError("objects.categories", "needs at least one category")


def generate_shards(cfg: ObjectsConfig, folder_of=lambda category: category) -> list:
    """One shard per object: ``<folder_of(category)>/<name>.usda`` relative to the job's root."""
    from ..jobs import Shard

    shards = []
    for c in cfg.categories:
        for index in range(cfg.start, cfg.start + cfg.count):
            name = object_name(c, cfg.seed, index)
            rel = os.path.join(folder_of(c), f"{name}.usda")
            shards.append(Shard(key=f"{c}/{cfg.seed}/{index:06d}", args={"category": c, "seed": cfg.seed, "index": index,
                                                                          "out": rel}, outputs=(rel,)))
    return shards


def generate_shard(ctx, shard, settings) -> dict:
    """Shard function of the objects stage: generate one object, write its USD."""
    from ..scenes.object_usd import write_object_usd

    a = shard.args
    asset = generate_object(a["category"], a["seed"], a["index"])
    write_object_usd(asset, ctx.path(a["out"]))
    return asset.summary()


def generate_job(cfg: ObjectsConfig, folder_of=lambda category: category):
    from ..jobs import StageJob

    return StageJob(name="objects", settings={"generator_version": GENERATOR_VERSION}, shards=tuple(generate_shards(cfg, folder_of)),
                    fn=generate_shard, unit="objects")


def generate_batch(category: str, count: int, seed: int, out: str, start: int = 0, progress=None, executor=None,
                   restart: bool = False) -> list[dict]:
    """Write objects ``start .. start+count-1`` of a category to the folder ``out`` as USD; resumable.

    The folder's ``job.json`` records every object written (its hashes); a re-run keeps those
    whose files are intact and writes the rest, so a killed run continues where it stopped, and
    objects of other seeds or counts join the same folder. Every file is written atomically.
    Returns one record per object: ``{"path", "name", "status": "written" | "kept", **summary}``.
    """
    from ..jobs import Ledger, removed_if_nothing_done, run_stage

    cfg = ObjectsConfig(categories=(category,), count=count, seed=seed, start=start)
    job = generate_job(cfg, lambda c: "")
    led = Ledger.read(out, "job.json", "cordex-objects-job", 1, "objects folder")
    with removed_if_nothing_done(led), led.lock():
        if restart:
            led.forget(job.name)
        res = run_stage(led, job, executor, progress=progress, redo_hint="rerun with --restart, or pick another --out")
    ran = set(res.ran_keys)
    return [{"path": os.path.join(out, s.outputs[0]), "status": "written" if s.key in ran else "kept",
             **res.summaries[s.key]} for s in job.shards]


__all__ = ["CATEGORIES", "Category", "ObjectsConfig", "generate_job", "GENERATOR_VERSION", "ObjectAsset", "generate_object",
           "generate_batch", "import_mesh",
           "object_name", "parameter_ranges", "resolve_category"]
