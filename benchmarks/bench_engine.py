"""Benchmark: the data engine end to end on one device, from generated objects to image-grasp training pairs.

    python benchmarks/bench_engine.py --device cuda:0                             # both hands, nine categories, 4 objects each
    python benchmarks/bench_engine.py --device cuda:0 --count 16 --grasps 16 --views 1200 --out engine.json
    python benchmarks/bench_engine.py --count 1 --categories drill --hands inspire --iterations 20 --views 4   # CPU smoke

Stages, each timed on its own (after a warm-up that loads, and on a GPU compiles, every kernel once
on one object with tiny settings; ``--no-warmup`` times the cold start too), in this one process:

* ``objects``  --count objects of each of --categories, generated (``generate_object``, seed
  --object-seed) and written as USD (``write_object_usd``); host work.
* ``contacts`` per object its contact candidates: from its labelled regions (``contacts.from_regions``,
  the default, as ``contacts.source=regions`` in ``cordex run``), or with ``--contacts transfer``
  the category's built-in demo (made and ingested once per category, inside this stage's time)
  transferred to it (``transfer_to_object``, as the main job's default ``contacts`` stage).
* ``adapt``    per hand, --grasps grasps per object (``Adapter``: --iterations, --oversample, adapt.allow_missing
  on), all objects in one launch (``--adapt-objects`` per launch; the main job uses adapt.objects_per_shard = 16).
* ``verify``   per hand, every adapted grasp under the full D(R,O) protocol (``MixedVerifier``, the
  Verify stage's model: batches of --batch grasps, default ``verify.default_batch``: 4096 on a GPU,
  128 on the CPU, spanning objects in object order; a model built per batch, as ``verify_shard``).
* ``render``   --views views of every object rendered as the predictor's on-the-fly training samples
  do (``training.samples.RenderedSamples``): ``cube_views`` (object at a random pose in a 1 m cube,
  camera 0.35-0.7 m away, random light and background), one ``Renderer.render`` launch per
  --render-batch views with stereo depth noise, and --points object pixels picked per view on the
  device (``Renderer.sample_pixels``); synchronised.

The two headline numbers (``device-second``: one second of the device's wall time in this process;
on a GPU a GPU-second):

* verified successful grasps per device-second = successes (all hands) / seconds of objects +
  contacts + adapt + verify (the engine end to end up to verified grasps; the device-only stages
  adapt + verify alone are printed too).
* image-grasp pairs per device-hour with on-the-fly rendering = (views rendered per second) x
  3600: training renders a view of an object and pairs it with one of that object's verified
  successful grasps, so every rendered view of an object that has one is one pair; the grasps are
  made once and reused by every view (counted as 0 when no object has a verified grasp). The
  paper's own count pairs each of its 1,200 images per object with each of the object's ~10
  grasps (11 M pairs = 1.08 M images x ~10); the "paper-style" line counts that way over a dataset
  of these objects with --paper-views (1,200) views each: pairs = views x successes per object,
  time = the measured engine seconds + the views' render seconds.

Anchor: the paper, 11 M pairs in ~3 days on 48 A100s: ~3,200 pairs per GPU-hour. Goal: >= 1 M
pairs per H100-hour (on-the-fly). The printed ratios are against the anchor.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np
from bench_common import git_commit

ANCHOR_PAIRS_PER_GPU_HOUR = 11e6 / (3 * 24 * 48)  # ~3,183: the paper's 11 M pairs, 3 days, 48 A100
GOAL_PAIRS_PER_GPU_HOUR = 1e6


class Clock:
    """Stage timings: wall seconds, synchronised with the device at both ends."""

    def __init__(self, device):
        import warp as wp

        self.wp, self.device, self.rows = wp, device, []

    def time(self, stage: str, hand: str, fn, items=len):
        """``fn()`` timed; ``items(result)``: what it made (objects, grasps, views)."""
        self.wp.synchronize_device(self.device)
        t = time.perf_counter()
        out = fn()
        self.wp.synchronize_device(self.device)
        items = items(out)
        s = time.perf_counter() - t
        self.rows.append({"stage": stage, "hand": hand, "items": int(items), "seconds": s, "per_s": items / s if s > 0 else None})
        print(f"  {stage:9s} {hand:8s} {int(items):8d} items {s:9.2f} s", flush=True)
        return out


def make_objects(args, folder: str) -> list:
    """[(path, asset)] of --count objects per category, written as USD."""
    from cordex_warp.objects import generate_object
    from cordex_warp.scenes.object_usd import write_object_usd

    out = []
    for cat in args.categories.split(","):
        for i in range(args.count):
            a = generate_object(cat, args.object_seed, i)
            p = os.path.join(folder, "objects", f"{a.name}.usda")
            os.makedirs(os.path.dirname(p), exist_ok=True)
            write_object_usd(a, p)
            out.append((p, a))
    return out


def make_contacts(objects, args, folder: str, device) -> list:
    """One ContactSet per object: from its regions, or transferred from its category's built-in demo."""
    from cordex_warp.contacts import from_regions

    if args.contacts == "regions":
        return [from_regions(a, p) for p, a in objects]
    from cordex_warp.demo import Demo, IngestedDemo, ingest, make_demo
    from cordex_warp.transfer import TransferConfig, transfer_to_object

    cfg, demos, out = TransferConfig(), {}, []
    for p, a in objects:
        if a.category not in demos:
            d = os.path.join(folder, "demos", a.category)
            make_demo(a.category, d, device=device)
            ingest(d)
            demos[a.category] = (Demo.load(d), IngestedDemo.load(d))
        out.append(transfer_to_object(*demos[a.category], a, cfg, device, object_path=p).contacts)
    return out


def adapt(hand, objects, contacts, args, device, iterations=None, num=None) -> dict:
    """Grasps of every object (launches of --adapt-objects objects), joined; object_index into ``objects``."""
    from cordex_warp.adapt import AdaptConfig, Adapter

    num = num or args.grasps
    kw = {"oversample": args.oversample} if args.oversample is not None else {}
    cfg = AdaptConfig(num=num, iterations=args.iterations if iterations is None else iterations, seed=args.seed,
                      allow_missing=True, **kw)
    step = args.adapt_objects or len(objects)
    parts = []
    for g in range(0, len(objects), step):
        r = Adapter(hand, [a for _, a in objects[g:g + step]], contacts[g:g + step], device, cfg).run(num)
        r["object_index"] = r["object_index"] + g
        parts.append(r)
    return {k: np.concatenate([p[k] for p in parts]) for k in ("root_pos", "root_quat", "q", "object_index")}


def verify(hand, hand_usd, objects, grasps, cfg, batch: int, device) -> dict:
    """Every grasp verified in batches of ``batch`` spanning objects (object order); verdicts in that order."""
    from cordex_warp.verify import MixedVerifier

    order = np.argsort(grasps["object_index"], kind="stable")
    oi = grasps["object_index"][order]
    q = np.clip(grasps["q"][order], hand.lower, hand.upper)
    success, stable = [], []
    for c in range(0, len(order), batch):
        sl = slice(c, c + batch)
        used = list(dict.fromkeys(oi[sl].tolist()))
        v = MixedVerifier(hand, hand_usd, [objects[o] for o in used], [used.index(o) for o in oi[sl].tolist()], cfg, device)
        r = v.run(grasps["root_pos"][order][sl], grasps["root_quat"][order][sl], q[sl])
        success.append(r["success"])
        stable.append(r["stable"])
        del v
    return {"object_index": oi, "success": np.concatenate(success), "stable": np.concatenate(stable)}


def render(renderer, num_objects: int, views: int, args, seed: int = 0) -> int:
    """``views`` training views of every object, --render-batch per launch, with --points pixel picks each."""
    from cordex_warp.render import DepthNoise, cube_views

    objs = np.repeat(np.arange(num_objects), views)
    rng = np.random.default_rng(seed)
    noise = DepthNoise.preset("stereo")
    out, done = None, 0
    for c in range(0, len(objs), args.render_batch):
        part = objs[c:c + args.render_batch]
        vb = cube_views(np.arange(num_objects), len(part), rng, args.width, args.height, 45.0, (0.35, 0.7), objects=part)
        if out is not None and out["depth"].shape[0] != len(part):
            out = None
        out = renderer.render(vb, noise, seed=int(rng.integers(2 ** 31)), out=out, require_visible=False)
        renderer.sample_pixels(out, args.points, seed=int(rng.integers(2 ** 31)))
        done += len(part)
    return done


def warm_up(hands, objects, contacts, args, folder, device):
    """Every stage's kernels loaded (compiled on a GPU) on the first object with tiny settings."""
    from cordex_warp.hands import export_hand
    from cordex_warp.render import Renderer
    from cordex_warp.verify import VerifyConfig

    t = time.perf_counter()
    one = objects[:1]
    for name, h in hands.items():
        hand_usd = os.path.join(folder, f"{name}.usda")
        export_hand(h, "usd", hand_usd)
        g = adapt(h, one, contacts[:1], args, device, iterations=2, num=1)
        verify(h, hand_usd, one, g, VerifyConfig(close_steps=2, push_steps=1), 1, device)
    render(Renderer([one[0][1]], device), 1, 2, argparse.Namespace(**{**vars(args), "render_batch": 2}))
    import warp as wp

    wp.synchronize_device(device)
    print(f"warm-up {time.perf_counter() - t:.1f} s", flush=True)


def main():
    from cordex_warp.objects.categories import CATEGORIES

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--hands", default="inspire,shadow")
    ap.add_argument("--categories", default=",".join(sorted(CATEGORIES)))
    ap.add_argument("--count", type=int, default=4, help="objects per category")
    ap.add_argument("--object-seed", type=int, default=0, help="seed of the generated objects' stream")
    ap.add_argument("--contacts", choices=["regions", "transfer"], default="regions",
                    help="contacts from the labelled regions, or transferred from the category's built-in demo")
    ap.add_argument("--grasps", type=int, default=10, help="grasps per object and hand (the paper keeps 10 valid ones)")
    ap.add_argument("--iterations", type=int, default=None, help="adapt iterations (default: AdaptConfig's)")
    ap.add_argument("--oversample", type=int, default=None, help="adapt oversample (default: AdaptConfig's)")
    ap.add_argument("--seed", type=int, default=0, help="adapt seed")
    ap.add_argument("--adapt-objects", type=int, default=0, help="objects per adapt launch (0: all in one)")
    ap.add_argument("--batch", type=int, default=None, help="grasps per verify batch (default: verify.default_batch of the device)")
    ap.add_argument("--close-steps", type=int, default=None, help="shorter protocol (default: VerifyConfig's)")
    ap.add_argument("--push-steps", type=int, default=None)
    ap.add_argument("--views", type=int, default=64, help="views rendered per object")
    ap.add_argument("--render-batch", type=int, default=None, help="views per render launch (default: 512 on a GPU, 16 on the CPU)")
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--points", type=int, default=4096, help="object pixels picked per view on the device")
    ap.add_argument("--paper-views", type=int, default=1200, help="views per object of the paper-style dataset line")
    ap.add_argument("--no-warmup", action="store_true")
    ap.add_argument("--out", default=None, help="write the numbers as JSON here")
    args = ap.parse_args()
    if args.iterations is None:
        from cordex_warp.adapt import AdaptConfig

        args.iterations = AdaptConfig().iterations

    from cordex_warp.warp_setup import init_warp

    device = init_warp(args.device)
    import warp as wp

    from cordex_warp.hands import export_hand, load_hand
    from cordex_warp.render import Renderer
    from cordex_warp.verify import VerifyConfig, default_batch

    dev = wp.get_device(device)
    if args.render_batch is None:
        args.render_batch = 512 if dev.is_cuda else 16
    steps = {k: v for k, v in (("close_steps", args.close_steps), ("push_steps", args.push_steps)) if v is not None}
    vcfg = VerifyConfig(**steps)
    batch = int(args.batch or default_batch(device))
    hands = {n: load_hand(n) for n in args.hands.split(",")}
    clock = Clock(device)
    per_hand = {}
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_engine_") as folder:
        objects = clock.time("objects", "-", lambda: make_objects(args, folder))
        if not args.no_warmup:  # (the first object's contacts from its regions: the warm-up needs no transfer)
            from cordex_warp.contacts import from_regions

            warm_up(hands, objects, [from_regions(objects[0][1], objects[0][0])], args, os.path.join(folder, "warm"), device)
        contacts = clock.time("contacts", "-", lambda: make_contacts(objects, args, folder, device))
        for name, h in hands.items():
            hand_usd = os.path.join(folder, f"{name}.usda")
            export_hand(h, "usd", hand_usd)
            g = clock.time("adapt", name, lambda h=h: adapt(h, objects, contacts, args, device), lambda r: len(r["q"]))
            v = clock.time("verify", name, lambda h=h, g=g, hu=hand_usd: verify(h, hu, objects, g, vcfg, batch, device),
                           lambda r: len(r["success"]))
            per_hand[name] = {"grasps": len(v["success"]), "stable": int(v["stable"].sum()), "success": int(v["success"].sum()),
                              "objects_with_success": int(len(np.unique(v["object_index"][v["success"]])))}
            per_hand[name]["_succ_objects"] = set(np.unique(v["object_index"][v["success"]]).tolist())
        renderer = Renderer([a for _, a in objects], device)
        clock.time("render", "-", lambda: render(renderer, len(objects), args.views, args, seed=1), int)
    wall = time.perf_counter() - t_all

    rows = clock.rows
    sec = lambda stage: sum(r["seconds"] for r in rows if r["stage"] == stage)  # noqa: E731
    engine_s = sum(sec(s) for s in ("objects", "contacts", "adapt", "verify"))
    device_s = sec("adapt") + sec("verify")
    successes = sum(p["success"] for p in per_hand.values())
    with_success = set().union(*(p.pop("_succ_objects") for p in per_hand.values()))
    views_rendered = next(r["items"] for r in rows if r["stage"] == "render")
    views_per_s = views_rendered / sec("render")
    pairs_per_hour = views_per_s * 3600 if with_success else 0.0
    O = len(objects)
    # paper-style: per object --paper-views views x its successes (both hands), over the engine's time per object + the views' render time
    paper_pairs = args.paper_views * successes
    paper_s = engine_s + O * args.paper_views / views_per_s
    paper_per_hour = paper_pairs / paper_s * 3600

    commit = git_commit()
    print(f"\ndevice {getattr(dev, 'name', str(device))} ({device}), commit {commit}; {O} objects ({args.categories}, "
          f"{args.count} each), hands {args.hands}, contacts {args.contacts}, {args.grasps} grasps per object and hand, "
          f"{args.iterations} adapt iterations, verify batch {batch}, protocol {vcfg.close_steps} + {len(vcfg.directions)} x "
          f"{vcfg.push_steps} steps x {vcfg.substeps} substeps, {args.views} views per object ({args.width}x{args.height}, "
          f"{args.points} points, render batch {args.render_batch}){'' if not args.no_warmup else ', cold (no warm-up)'}")
    print(f"{'stage':9s} {'hand':8s} {'items':>8s} {'seconds':>9s} {'items/s':>10s}")
    for r in rows:
        print(f"{r['stage']:9s} {r['hand']:8s} {r['items']:8d} {r['seconds']:9.2f} {r['per_s'] or 0:10.2f}")
    print(f"{'engine':9s} {'all':8s} {successes:8d} {engine_s:9.2f} {successes / engine_s:10.3f}   (verified successes; objects to verify)")
    for n, p in per_hand.items():
        print(f"  {n}: {p['success']} of {p['grasps']} grasps verified successful (stable {p['stable']}), "
              f"{p['objects_with_success']} of {O} objects with one")
    print(f"verified successful grasps per device-second: {successes / engine_s:.3f} end to end "
          f"({successes / device_s if device_s else 0:.3f} over adapt + verify alone)")
    print(f"image-grasp pairs per device-hour, on the fly: {pairs_per_hour:,.0f} = {views_per_s:.1f} views/s x 3600 (one pair per "
          f"rendered view, paired with a verified grasp of its object; {len(with_success)} of {O} objects have one); "
          f"{pairs_per_hour / ANCHOR_PAIRS_PER_GPU_HOUR:.1f}x the paper's ~{ANCHOR_PAIRS_PER_GPU_HOUR:,.0f} per GPU-hour, "
          f"{pairs_per_hour / GOAL_PAIRS_PER_GPU_HOUR:.3f}x the 1 M goal")
    print(f"paper-style dataset (each of {args.paper_views} views per object paired with each of its verified grasps): "
          f"{paper_per_hour:,.0f} pairs per device-hour = {args.paper_views} x {successes} pairs / ({engine_s:.1f} s engine + "
          f"{O * args.paper_views / views_per_s:.1f} s render) x 3600; {paper_per_hour / ANCHOR_PAIRS_PER_GPU_HOUR:.1f}x the anchor")
    print(f"wall {wall:.1f} s in all (warm-up included)")
    if args.out:
        info = {"device": getattr(dev, "name", str(device)), "device_alias": str(device), "date": time.strftime("%Y-%m-%d"),
                "commit": commit, "host": platform.node(), "cpu_count": os.cpu_count(), "args": vars(args), "protocol": vcfg.to_dict(),
                "verify_batch": batch, "rows": rows, "hands": per_hand, "successes": successes, "engine_seconds": engine_s,
                "device_stage_seconds": device_s, "successes_per_s": successes / engine_s, "views_per_s": views_per_s,
                "pairs_per_hour": pairs_per_hour, "paper_style_pairs_per_hour": paper_per_hour,
                "anchor_pairs_per_gpu_hour": ANCHOR_PAIRS_PER_GPU_HOUR, "ratio_to_anchor": pairs_per_hour / ANCHOR_PAIRS_PER_GPU_HOUR}
        with open(args.out, "w") as f:
            json.dump(info, f, indent=1, default=str)


if __name__ == "__main__":
    main()
