"""The main job (``cordex run``): the stages chained over a run directory.

Stages, in order (each a :class:`cordex_warp.jobs.StageJob` whose shards are recorded in the
run's manifest, so a re-run resumes every stage where it stopped):

``hands``     the hands' USD assets (and their FK on the device)
``objects``   objects of every category (USD), registered by id with their hashes
``check``     every hand and object file loaded back in Newton
``split``     the deterministic train / val / test split per category
``demos``     each category's built-in demonstration, ingested (scale, fingertip contacts)
``contacts``  contact candidates per object: the demo's contacts transferred to it (or, with
              ``contacts.source=regions``, from its labelled regions: an oracle)
``adapt``     grasps per object and hand, optimised in Warp kernels
``verify``    every grasp checked in a batched Newton simulation, batches spanning objects
``scenes``    per object its best verified grasp as a USD scene; a viewer page per hand
``render``    RGB-D views of every object

Training will join them. Settings are the stage configs of
:class:`RunSettings`; a stage run with other settings is refused unless it is redone
(``restart``, or ``from_stage``: that stage and the stages after it that depend on it).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from .adapt import AdaptConfig
from .config import build, setting, to_dict, validate
from .contacts import ContactsConfig, ContactSource
from .demo import DemoConfig
from .errors import CordexError
from .objects import ObjectsConfig
from .render import RenderConfig
from .rundir import RunDir, SplitConfig, assign_split
from .transfer import TransferConfig
from .verify import VerifyConfig

STAGES = ("hands", "objects", "check", "split", "demos", "contacts", "adapt", "verify", "scenes", "render")
DEPENDS = {"hands": (), "objects": (), "check": ("hands", "objects"), "split": ("objects",), "demos": (),
           "contacts": ("objects", "demos"), "adapt": ("hands", "contacts"), "verify": ("adapt",), "scenes": ("verify",),
           "render": ("objects",)}


@dataclass(kw_only=True)
class RunConfig:
    """What ``cordex run`` does (``--set run.KEY=VALUE``)."""

    SECTION: ClassVar[str] = "run"
    hands: tuple = setting(("shadow", "inspire"), cli=False, help="hands (built-in names)")
    check_newton: bool = setting(True, option="--newton", help="load every written USD file in Newton as a check")
    adapt: bool = setting(True, help="adapt grasps (and what follows: verify, scenes)")
    verify: bool = setting(True, help="verify the adapted grasps in Newton")
    scenes: bool = setting(True, help="write each object's best grasp as a USD scene and a viewer page per hand")
    render: bool = setting(True, help="render RGB-D views of every object")

    def __post_init__(self):
        from .hands import list_hands

        validate(self)
        self.hands = tuple(dict.fromkeys(self.hands))
        bad = [h for h in self.hands if h not in list_hands()]
        if bad or not self.hands:
            raise CordexError(f"hand '{bad[0] if bad else ''}'", f"choose among the built-in hands ({', '.join(list_hands())})")


SECTIONS = {"run": RunConfig, "objects": ObjectsConfig, "split": SplitConfig, "demo": DemoConfig, "contacts": ContactsConfig,
            "transfer": TransferConfig, "adapt": AdaptConfig, "verify": VerifyConfig, "render": RenderConfig}


@dataclass(kw_only=True)
class RunSettings:
    """Every stage's settings for one run."""

    run: RunConfig = field(default_factory=RunConfig)
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    demo: DemoConfig = field(default_factory=DemoConfig)
    contacts: ContactsConfig = field(default_factory=ContactsConfig)
    transfer: TransferConfig = field(default_factory=TransferConfig)
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    @classmethod
    def build(cls, values: dict | None = None, sets: dict | None = None, labels: dict | None = None) -> "RunSettings":
        """From ``values`` ({section: {field: value}}, e.g. CLI options) then ``sets`` ({section: {key: text}})."""
        unknown = sorted(set(sets or {}) - set(SECTIONS))
        if unknown:
            raise CordexError(f"--set {unknown[0]}.…", f"unknown section (sections: {', '.join(SECTIONS)})")
        return cls(**{name: build(c, (values or {}).get(name), (sets or {}).get(name), (labels or {}).get(name))
                      for name, c in SECTIONS.items()})

    def to_dict(self) -> dict:
        return {name: to_dict(getattr(self, name)) for name in SECTIONS}


# ----------------------------------------------------------------------------------- shard functions
def _hand_shard(ctx, shard, settings) -> dict:
    from .hands import export_hand, load_hand
    from .kernels.fk import fk
    from .warp_setup import init_warp

    hand = load_hand(shard.args["hand"])
    export_hand(hand, "usd", ctx.path(shard.args["output"]))
    device = init_warp(ctx.device)
    res = fk(hand, np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.zeros((1, hand.dof)), device=device)
    tips = res["points"][0, hand.point_slices["fingertip"]]
    mid = hand.fingers.index("middle") if "middle" in hand.fingers else 0
    s = hand.summary()
    return {"name": hand.name, "dof": hand.dof, "num_joints": s["num_joints"], "usd": shard.args["output"],
            "palm_to_middle_tip_m": round(float(np.linalg.norm(tips[mid])), 6), "contact_candidates": s["points"]["contact_candidates"]}


def _check_shard(ctx, shard, settings) -> dict:
    import newton

    from .warp_setup import init_warp

    kind, rel = shard.args["kind"], shard.args["file"]
    path = ctx.path(rel)
    device = init_warp(ctx.device)  # the run's device: on a GPU machine the CPU's kernels need not be compiled for this
    b = newton.ModelBuilder()
    try:
        b.add_usd(path, floating=False if kind == "hand" else None)
        m = b.finalize(device=device)
    except Exception as e:  # Newton's loaders raise many types
        raise CordexError(path, f"Newton could not load this {kind}: {str(e).splitlines()[0][:200]}") from None
    if m.body_count == 0 or m.shape_count == 0:
        raise CordexError(path, f"Newton loaded no bodies/shapes from this {kind}")
    return {"bodies": int(m.body_count), "shapes": int(m.shape_count)}


def _split_shard(ctx, shard, settings) -> dict:
    from .npz_io import write_json_atomic

    split = assign_split([tuple(x) for x in shard.args["objects"]], SplitConfig(**settings["split"]))
    write_json_atomic(ctx.path(shard.args["output"]), split)
    return {"split": split}


def _contacts_shard(ctx, shard, settings) -> dict:
    from .contacts import from_regions
    from .scenes.object_usd import read_object_usd

    cfg = ContactsConfig(**settings["contacts"])
    p = ctx.path(shard.args["object"])
    cs = from_regions(read_object_usd(p), p, k=cfg.k, seed=cfg.seed, samples=cfg.samples, spacing=cfg.spacing)
    cs.save(ctx.path(shard.args["output"]))
    return {"fingers": {f: len(c["confidence"]) for f, c in cs.fingers.items()}}


def _scenes_shard(ctx, shard, settings) -> dict:
    """Per object its best verified grasp (lowest energy among the successes; the lowest energy
    when none succeeds) as a USD scene, and one viewer page of every object, grasps best first."""
    from .grasps import GraspSet
    from .hands import load_hand
    from .scenes.grasp_scene import write_scene_of_grasp
    from .scenes.object_usd import read_object_usd
    from .verify import VerifyResults
    from .viewer import SceneView

    a = shard.args
    hand = load_hand(a["hand"])
    view = SceneView(camera=None)
    out = {}
    for o in a["objects"]:
        gpath = ctx.path(o["grasps"])
        gs = GraspSet.load(gpath)
        ok = fail = None
        if o.get("verify"):
            res = VerifyResults.load(ctx.path(o["verify"])).check_for(gpath, ctx.path(o["verify"]))
            ok, fail = res.arrays["success"].astype(bool), res.arrays["failure"]
        energy = gs.arrays["energy"]
        order = np.lexsort((energy, ~ok)) if ok is not None else np.argsort(energy, kind="stable")
        best = int(order[0])
        write_scene_of_grasp(ctx.path(o["scene"]), hand, ctx.path(a["hand_usd"]), ctx.path(o["object"]), gs.arrays, best,
                             hand_contacts=False)
        asset = read_object_usd(ctx.path(o["object"]))
        view.begin_group(f"{o['id']} ({int(ok.sum())}/{len(ok)} verified)" if ok is not None else o["id"])
        view.add_object(asset)
        labels = [f"grasp {i}" + ("" if ok is None else (": verified" if ok[i] else f": {fail[i] or 'failed'}")) for i in order]
        view.add_grasps(hand, gs.arrays["root_pos"][order], gs.arrays["root_quat"][order], gs.arrays["q"][order],
                        None if ok is None else ok[order], labels=labels)
        out[o["id"]] = {"best": best, "verified": None if ok is None else bool(ok[best]), "scene": o["scene"]}
    view.end_group()
    view.write_html(ctx.path(a["page"]))
    return {"objects": out, "page": a["page"]}


# ----------------------------------------------------------------------------------- stage plans
def _hands_job(s: RunSettings):
    from .jobs import Shard, StageJob

    return StageJob(name="hands", settings={}, unit="hands", fn=_hand_shard, shards=tuple(
        Shard(key=h, args={"hand": h, "output": f"hands/{h}.usda"}, outputs=(f"hands/{h}.usda",)) for h in s.run.hands))


def _object_jobs(run: RunDir, s: RunSettings, device) -> dict:
    """The StageJobs after ``objects``, over the registered objects (in id order)."""
    import dataclasses

    from .adapt import adapt_job
    from .demo import demos_job
    from .jobs import Shard, StageJob
    from .render import render_job
    from .transfer import transfer_job
    from .verify import default_batch, verify_job, verify_shards

    reg = run.objects
    ids = list(reg)
    hands = s.run.hands
    jobs = {}
    files = [("hand", f"hands/{h}.usda") for h in hands] + [("object", reg[i]["path"]) for i in ids]
    jobs["check"] = StageJob(name="check", settings={}, unit="files", fn=_check_shard, shards=tuple(
        Shard(key=rel, args={"kind": kind, "file": rel}, inputs=(rel,), gpu=1 / 16)  # a small share: many load at once
        for kind, rel in files))
    jobs["split"] = StageJob(name="split", settings={"split": to_dict(s.split)}, defaults={"split": to_dict(SplitConfig())},
                             unit="objects", fn=_split_shard, shards=(
        Shard(key="split", args={"objects": [[i, reg[i]["category"]] for i in ids], "output": "split.json"},
              outputs=("split.json",), size=len(ids)),))
    cats = sorted({reg[i]["category"] for i in ids})
    jobs["demos"] = demos_job(s.demo, cats, lambda c: f"demos/{c}")
    if s.contacts.source == ContactSource.DEMO:
        tj = transfer_job(s.transfer, lambda c: f"demos/{c}", [{"id": i, "object": reg[i]["path"], "category": reg[i]["category"]}
                                                               for i in ids], lambda i: f"contacts/{i}.json", run.root)
        jobs["contacts"] = dataclasses.replace(tj, name="contacts", settings={"contacts": to_dict(s.contacts), **tj.settings},
                                               defaults={"contacts": to_dict(ContactsConfig()), **tj.defaults})
    else:
        jobs["contacts"] = StageJob(name="contacts", settings={"contacts": to_dict(s.contacts)},
                                    defaults={"contacts": to_dict(ContactsConfig())}, unit="objects", fn=_contacts_shard,
                                    shards=tuple(Shard(key=i, args={"object": reg[i]["path"], "output": f"contacts/{i}.json"},
                                                       inputs=(reg[i]["path"],), outputs=(f"contacts/{i}.json",)) for i in ids))
    objs = [{"id": i, "object": reg[i]["path"], "contacts": f"contacts/{i}.json"} for i in ids]
    adapt = [adapt_job(s.adapt, h, None, objs, out_of=lambda i, h=h: f"grasps/{h}/{i}.npz") for h in hands]
    jobs["adapt"] = StageJob(name="adapt", settings=adapt[0].settings, defaults=adapt[0].defaults, unit="grasps", fn=adapt[0].fn,
                             shards=tuple(x for j in adapt for x in j.shards))
    # per hand, the objects in id order packed whole into batches of up to verify.batch grasps (a
    # batch spans as many objects as fit, each world holding its grasp's object): one shard each,
    # writing each object's results file
    batch = int(s.verify.batch or default_batch(device))
    vshards = []
    for h in hands:
        sets = [{"grasps": f"grasps/{h}/{i}.npz", "indices": list(range(s.adapt.num)), "objects": {i: reg[i]["path"]},
                 "output": f"verify/{h}/{i}.npz"} for i in ids]
        vshards += verify_shards(sets, batch, key_prefix=f"{h}/", hand=h, hand_usd=f"hands/{h}.usda")
    jobs["verify"] = verify_job(s.verify, vshards)
    sshards = []
    for h in hands:
        objs_h = [{"id": i, "object": reg[i]["path"], "grasps": f"grasps/{h}/{i}.npz",
                   "verify": f"verify/{h}/{i}.npz" if s.run.verify else None, "scene": f"scenes/{h}/{i}.usda"} for i in ids]
        inputs = [f"hands/{h}.usda"] + [x for o in objs_h for x in (o["object"], o["grasps"], o["verify"]) if x]
        sshards.append(Shard(key=h, args={"hand": h, "hand_usd": f"hands/{h}.usda", "objects": objs_h, "page": f"views/{h}.html"},
                             inputs=tuple(dict.fromkeys(inputs)), outputs=tuple([o["scene"] for o in objs_h] + [f"views/{h}.html"]),
                             size=len(ids)))
    jobs["scenes"] = StageJob(name="scenes", settings={"verified": s.run.verify}, unit="objects", fn=_scenes_shard,
                              shards=tuple(sshards))
    jobs["render"] = render_job(s.render, [{"id": i, "object": reg[i]["path"]} for i in ids], "renders")
    return jobs


def _enabled(s: RunSettings) -> list[str]:
    on = ["hands", "objects"]
    if s.run.check_newton:
        on.append("check")
    on += ["split"] + (["demos"] if s.contacts.source == ContactSource.DEMO else []) + ["contacts"]
    if s.run.adapt:
        on.append("adapt")
        if s.run.verify:
            on.append("verify")
        if s.run.scenes:
            on.append("scenes")
    if s.run.render:
        on.append("render")
    return on


def downstream(stage: str) -> list[str]:
    """``stage`` and every stage that depends on it, in stage order."""
    out = {stage}
    for name in STAGES:
        if any(d in out for d in DEPENDS[name]):
            out.add(name)
    return [n for n in STAGES if n in out]


def run_pipeline(out: str, settings: RunSettings | None = None, device=None, executor=None, progress=None,
                 restart: bool = False, from_stage: str | None = None, log=print) -> dict:
    """Run (or resume) every enabled stage over the run directory ``out``; returns a summary."""
    import time

    from .jobs import run_stage
    from .render import write_dataset_manifest
    from .warp_setup import init_warp

    s = settings or RunSettings()
    if from_stage is not None and from_stage not in STAGES:
        raise CordexError(f"--from {from_stage}", f"not a stage (stages: {', '.join(STAGES)})")
    device = init_warp(device)
    run = RunDir.open(out)
    t0 = time.time()
    summary: dict = {"out": out, "device": str(device), "stages": {}}
    hint = "rerun with --from {stage} to redo that stage and what depends on it, or --restart to redo the whole run"
    from .jobs import check_settings, removed_if_nothing_done
    from .objects import generate_job

    with removed_if_nothing_done(run.ledger), run.lock():
        redo = list(run.stage_names()) if restart else \
            [n for n in downstream(from_stage) if n in run.data["stages"]] if from_stage is not None else []
        enabled = _enabled(s)
        planned = [_hands_job(s), generate_job(s.objects)] + [j for n, j in _object_jobs(run, s, device).items() if n in enabled]
        for job in planned:  # every stage's settings before anything is written
            if job.name not in redo:
                check_settings(run.ledger, job, hint.replace("{stage}", job.name))
        run.forget_stages(redo)
        if restart or from_stage == "objects":
            run.data["objects"] = {}
        run.data["settings"] = s.to_dict()
        run.data["hands"] = {h: {"path": f"hands/{h}.usda", "source": "builtin"} for h in s.run.hands}
        run.save()

        def stage(job, subset_ok=False):
            r = run_stage(run.ledger, job, executor, device, progress, redo_hint=hint, subset_ok=subset_ok)
            summary["stages"][job.name] = {"shards": len(job.shards), "ran": r.ran, "reused": r.reused, "redone": r.redone,
                                           "seconds": round(r.seconds, 2), "rate": r.rate, "unit": job.unit}
            return r

        hands = stage(_hands_job(s))
        objects = stage(generate_job(s.objects, lambda c: os.path.join("objects", c)))
        recs = run.ledger.shard_records("objects")
        reg = {}
        for sh in generate_job(s.objects).shards:
            summ = objects.summaries[sh.key]
            rel = os.path.join("objects", sh.args["category"], os.path.basename(sh.outputs[0]))
            reg[summ["name"]] = {"category": sh.args["category"], "path": rel, "sha256": recs[sh.key]["outputs"][rel]["sha256"],
                                 "source": "generated", "seed": sh.args["seed"], "index": sh.args["index"]}
        run.register_objects(reg)
        run.check_objects()
        run.save()
        jobs = _object_jobs(run, s, device)
        results = {"hands": hands, "objects": objects}
        for name in ("check", "split", "demos", "contacts", "adapt", "verify", "scenes", "render"):
            if name not in enabled:
                continue
            results[name] = stage(jobs[name])
            if name == "split":
                for oid, sp in results[name].summaries["split"]["split"].items():
                    run.objects[oid]["split"] = sp
                run.save()
            if name == "render":
                write_dataset_manifest(run.path("renders"), s.render, jobs["render"],
                                       [{"id": i, "object": run.objects[i]["path"]} for i in run.objects], run.root)
        summary["seconds"] = round(time.time() - t0, 2)
        run.data["last_run"] = {"seconds": summary["seconds"], "device": str(device)}
        run.save()
    return _summarise(run, s, results, summary)


def _summarise(run: RunDir, s: RunSettings, results: dict, summary: dict) -> dict:
    summary["hands"] = [results["hands"].summaries[h] for h in s.run.hands]
    cats: dict = {}
    for oid, o in run.objects.items():
        r = results["objects"].summaries.get(f"{o['category']}/{o['seed']}/{o['index']:06d}", {})
        cats.setdefault(o["category"], []).append({"id": oid, "path": o["path"], "split": o.get("split"),
                                                   "extent_m": r.get("extent_m"), "mass_kg": r.get("mass_kg"),
                                                   "regions": sorted(r.get("regions", {}))})
    summary["categories"] = cats
    summary["objects"] = {"count": len(run.objects), "written": results["objects"].ran, "kept": results["objects"].reused}
    if "check" in results:
        vals = list(results["check"].summaries.values())
        summary["newton"] = {"loaded": len(vals), "bodies": sum(v["bodies"] for v in vals), "shapes": sum(v["shapes"] for v in vals)}
    rows = []
    if "adapt" in results:
        for h in s.run.hands:
            mine = [summ for key, summ in results["adapt"].summaries.items() if key.startswith(f"{h}/")]
            per = {oid: v for summ in mine for oid, v in summ["objects"].items()}

            def med(k, per=per):
                vals = [v[k] for v in per.values() if v.get(k) is not None]
                return float(np.median(vals)) if vals else None

            row = {"hand": h, "grasps": int(sum(v["grasps"] for v in per.values())), "contact_distance_mm": med("contact_distance_mm"),
                   "target_distance_mm": med("target_distance_mm"), "penetration_mm": med("penetration_mm"),
                   "within_2mm_and_1mm": float(np.mean([v["within_2mm_and_1mm"] for v in per.values()])) if per else None,
                   "seconds": round(sum(summ["seconds"] for summ in mine), 2)}
            if "verify" in results:
                vs = [v for key, v in results["verify"].summaries.items() if key.startswith(f"{h}/")]
                row["verify"] = {k: int(sum(v.get(k, 0) for v in vs))
                                 for k in ("grasps", "stable", "functional", "avoid_contact", "success", "ejected", "second_opinion_rejected",
                                           "overflowed")}
            if "scenes" in results:
                sc = results["scenes"].summaries[h]
                row["scenes"] = len(sc["objects"])
                row["scenes_verified"] = int(sum(bool(v["verified"]) for v in sc["objects"].values()))
                row["view"] = os.path.join(run.root, sc["page"])
            rows.append(row)
    summary["adapt"] = rows
    if "render" in results:
        r = results["render"]
        summary["render"] = {"views": int(sum(sh.get("views", 0) for sh in r.summaries.values())), "rendered": r.items_run,
                             "out": os.path.join(run.root, "renders")}
    return summary


def run_status(out: str) -> dict:
    return RunDir.open(out, create=False).status(STAGES)


__all__ = ["RunConfig", "RunSettings", "SECTIONS", "STAGES", "run_pipeline", "run_status", "downstream"]
