"""The run directory: one folder holding a whole run of the data engine, its manifest and its artefacts.

Layout (every path in the manifest is relative to the folder, so a run can be moved or copied to
another machine and resumed there)::

    RUN/run.json                      the manifest (format "cordex-run", version 1; docs/run_directory.md)
    RUN/.lock                         held by the one process working here
    RUN/journal/<stage>.jsonl         finished shards of a running stage (folded into run.json at its end)
    RUN/hands/<hand>.usda             hand assets
    RUN/objects/<category>/<id>.usda  object assets (the registry in run.json: id, category, path, SHA-256, split)
    RUN/split.json                    {object id: "train" | "val" | "test"}
    RUN/contacts/<id>.json            contact candidates per fingertip
    RUN/grasps/<hand>/<id>.npz        adapted grasp sets
    RUN/verify/<hand>/<id>.npz        their verification in Newton
    RUN/scenes/<hand>/<id>.usda       each object's best verified grasp as a USD scene
    RUN/views/<hand>.html             a static viewer page of every object, one grasp at a time
    RUN/renders/<id>/views_NNNNN.npz  RGB-D views (RUN/renders/manifest.json indexes them)

Artefacts are keyed by object id, never by list order. :class:`RunDir` reads and writes the
manifest, holds the lock, keeps the object registry and checks its files against their recorded
hashes; :mod:`cordex_warp.pipeline` runs the stages over it through :mod:`cordex_warp.jobs`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass
from typing import ClassVar

from . import __version__
from .config import Choice, setting, validate
from .errors import CordexError
from .jobs import HASHES, Ledger, Status, stage_progress

FORMAT, VERSION = "cordex-run", 1
MANIFEST = "run.json"


class Split(Choice):
    TRAIN = "train"
    VAL = "val"
    TEST = "test"


@dataclass(kw_only=True)
class SplitConfig:
    """The train / val / test split of each category (``--set split.KEY=VALUE``). The paper holds out
    2 of 100 objects per category for validation and 3 for testing."""

    SECTION: ClassVar[str] = "split"
    val_fraction: float = setting(0.02, min=0, max=1, help="share of each category's objects held out for validation")
    test_fraction: float = setting(0.03, min=0, max=1, help="share of each category's objects held out for testing")
    seed: int = setting(0, min=0, help="seed of the deterministic assignment")

    def __post_init__(self):
        validate(self)
        if self.val_fraction + self.test_fraction > 1:
            raise CordexError("split", "val_fraction + test_fraction must be <= 1")


def assign_split(objects: list[tuple[str, str]], cfg: SplitConfig) -> dict[str, str]:
    """{id: split} for (id, category) pairs: per category, objects ordered by a hash of (seed, id);
    the first ``round(test_fraction * n)`` go to test, the next ``round(val_fraction * n)`` to val."""
    by_cat: dict[str, list[str]] = {}
    for oid, cat in objects:
        by_cat.setdefault(cat, []).append(oid)
    out = {}
    for _, ids in sorted(by_cat.items()):
        order = sorted(ids, key=lambda i: hashlib.sha256(f"{cfg.seed}:{i}".encode()).hexdigest())
        n = len(order)
        n_test = int(round(cfg.test_fraction * n))
        n_val = min(n - n_test, int(round(cfg.val_fraction * n)))
        for k, oid in enumerate(order):
            out[oid] = Split.TEST.value if k < n_test else Split.VAL.value if k < n_test + n_val else Split.TRAIN.value
    return out


_COUNTS = ("shards_total", "shards_done", "items_total")
_TEXTS = ("settings_hash", "cordex_version", "unit", "started", "finished")


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _seconds(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0


def check_stage_records(path: str, data: dict):
    """Refuse a manifest whose stage records hold fields of the wrong kind (a status that is none of
    :class:`~cordex_warp.jobs.Status`, a count or time that is not a number >= 0, shards that are not
    a mapping of shard records...), naming the field; the stage code trusts them."""
    def bad(field: str, value, what: str):
        shown = json.dumps(value)
        shown = shown if len(shown) <= 40 else shown[:37] + "..."
        raise CordexError(path, f"{field} is {shown}, not {what}; restore the run directory manifest from a copy, "
                                f"or start again in another folder")

    for name, rec in data.get("stages", {}).items():
        at = f"stages.{name}"
        if "status" in rec and rec["status"] not in {s.value for s in Status}:
            bad(f"{at}.status", rec["status"], "one of " + ", ".join(s.value for s in Status))
        for k in _COUNTS:
            if rec.get(k) is not None and not _count(rec[k]):
                bad(f"{at}.{k}", rec[k], "a whole number >= 0")
        if "seconds" in rec and not _seconds(rec["seconds"]):
            bad(f"{at}.seconds", rec["seconds"], "a number >= 0")
        for k in _TEXTS:
            if rec.get(k) is not None and not isinstance(rec[k], str):
                bad(f"{at}.{k}", rec[k], "a string")
        if rec.get("settings") is not None and not isinstance(rec["settings"], dict):
            bad(f"{at}.settings", rec["settings"], "a mapping of settings")
        shards = rec.get("shards")
        if shards is None:
            continue
        if not isinstance(shards, dict):
            bad(f"{at}.shards", shards, "a mapping of shard records")
        for key, srec in shards.items():
            sat = f"{at}.shards.{key}"
            if not isinstance(srec, dict):
                bad(sat, srec, "a shard record (a mapping)")
            if "seconds" in srec and not _seconds(srec["seconds"]):
                bad(f"{sat}.seconds", srec["seconds"], "a number >= 0")
            for k in ("inputs", "outputs"):
                if srec.get(k) is not None and not isinstance(srec[k], dict):
                    bad(f"{sat}.{k}", srec[k], "a mapping of files")
            for rel, out in (srec.get("outputs") or {}).items():
                if not isinstance(out, dict):
                    bad(f"{sat}.outputs.{rel}", out, "a file record (a mapping)")


class RunDir:
    """A run directory (see the module docstring)."""

    def __init__(self, ledger: Ledger):
        self.ledger = ledger
        self.root = ledger.root
        check_stage_records(ledger.manifest_path, ledger.data)
        self._defaults()

    def _defaults(self):
        from .jobs import _now

        d = self.ledger.data
        d.setdefault("cordex_version", __version__)
        d.setdefault("created", _now())
        d.setdefault("settings", {})
        d.setdefault("hands", {})
        d.setdefault("objects", {})

    @classmethod
    def open(cls, root: str, create: bool = True) -> "RunDir":
        if os.path.isfile(root):
            raise CordexError(root, "is a file; a run directory is a folder")
        man = os.path.join(root, MANIFEST)
        if not os.path.exists(man):
            if not create:
                raise CordexError(root, "not a run directory (no run.json); start one with `cordex run --out DIR`")
            if os.path.isdir(root) and any(not n.startswith(".") for n in os.listdir(root)):
                raise CordexError(root, "exists and is not a run directory (no run.json); pick an empty or new folder")
        return cls(Ledger.read(root, MANIFEST, FORMAT, VERSION, "run directory"))

    # ------------------------------------------------------------------ manifest
    @property
    def data(self) -> dict:
        return self.ledger.data

    def lock(self):
        """The run's lock; run.json is read again once it is held."""
        from .jobs import RootLock

        def reload():
            self.ledger.reload()
            check_stage_records(self.ledger.manifest_path, self.ledger.data)
            self._defaults()

        return RootLock(os.path.join(self.root, ".lock"), self.root, on_acquire=reload)

    def save(self):
        self.data["cordex_version"] = __version__
        self.ledger.save()

    def path(self, rel: str) -> str:
        return os.path.join(self.root, rel)

    @property
    def objects(self) -> dict:
        """The object registry: id -> {category, path, sha256, split, source, ...}, sorted by id."""
        return self.data["objects"]

    def object_ids(self, split: str | None = None, category: str | None = None) -> list[str]:
        return [i for i, o in self.objects.items() if (split is None or o.get("split") == split)
                and (category is None or o["category"] == category)]

    def register_objects(self, entries: dict):
        """Replace the registry with ``entries`` (id -> record), keeping the splits already assigned."""
        old = self.objects
        self.data["objects"] = {i: {**entries[i], **({"split": old[i]["split"]} if "split" in old.get(i, {}) else {})}
                                for i in sorted(entries)}

    def check_objects(self):
        """Every registered object file exists and holds what was registered (its SHA-256)."""
        for oid, o in self.objects.items():
            p = self.path(o["path"])
            if not os.path.isfile(p):
                raise CordexError(p, f"object '{oid}' of this run is missing; restore it, or rerun with --from objects")
            if HASHES.sha(p) != o.get("sha256"):
                raise CordexError(p, f"changed since it was registered as object '{oid}' (its SHA-256 differs); restore it, "
                                     f"or rerun with --from objects to make it again")

    # ------------------------------------------------------------------ stages
    def stage_names(self) -> list[str]:
        return list(self.data["stages"])

    def forget_stages(self, names):
        """Remove the recorded outputs of these stages and their records (to redo them)."""
        for name in names:
            for rec in self.ledger.shard_records(name).values():
                for rel in rec.get("outputs") or {}:
                    p = self.path(rel)
                    if os.path.isfile(p):
                        os.remove(p)
            self.ledger.forget(name)
        if "render" in names and os.path.isfile(self.path("renders/manifest.json")):
            os.remove(self.path("renders/manifest.json"))  # the index of the render shards just removed
        if os.path.isdir(self.path("journal")) and not os.listdir(self.path("journal")):
            os.rmdir(self.path("journal"))

    def status(self, order=None) -> dict:
        """Each stage's progress (status, shards done / total, items, seconds), the objects per
        category and split, and the hands."""
        names = [n for n in (order or []) if n in self.data["stages"]] + [n for n in self.data["stages"] if n not in (order or [])]
        cats: dict = {}
        for o in self.objects.values():
            c = cats.setdefault(o["category"], {"train": 0, "val": 0, "test": 0, "objects": 0})
            c["objects"] += 1
            if o.get("split") in c:
                c[o["split"]] += 1
        return {"run": self.root, "format": FORMAT, "version": self.data.get("version"), "cordex_version": self.data.get("cordex_version"),
                "created": self.data.get("created"), "hands": sorted(self.data["hands"]), "objects": len(self.objects),
                "categories": cats, "stages": [stage_progress(self.ledger, n) for n in names]}


__all__ = ["RunDir", "Split", "SplitConfig", "assign_split", "FORMAT", "VERSION", "MANIFEST"]
