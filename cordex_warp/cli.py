"""The ``cordex`` command. Thin: parses arguments, calls a stage, prints a summary.

Every command prints a human summary, or with ``--json`` one JSON document on stdout. Bad input
exits with status 2 and a one-line ``error:`` message naming the input.
"""

from __future__ import annotations

import json
import os
import sys
import time

import click
import numpy as np

from . import __version__
from .errors import CordexError


def _emit(as_json: bool, data: dict, human: str):
    if as_json:
        click.echo(json.dumps(data, indent=1, default=_json_default))
    else:
        click.echo(human)


def _json_default(o):
    import numpy as np

    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.integer, np.floating)):
        return o.item()
    raise TypeError(type(o))


class _Group(click.Group):
    """Turns CordexError into a clean message and exit status 2."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except CordexError as e:
            click.echo(f"error: {e}", err=True)
            ctx.exit(2)


json_option = click.option("--json", "as_json", is_flag=True, help="Print a machine-readable JSON summary.")


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cordex")
def main():
    """cordex-warp: functional dexterous grasps from one demonstration (CorDex on Warp/Newton).

    \b
    Stages so far:
      objects   generate the nine categories, import your own meshes (USD assets)
      hands     built-in Shadow / Inspire hands, any MJCF/URDF hand, export
      contacts  candidate contacts per fingertip (from labelled regions, for now)
      adapt     batched grasp optimisation in Warp kernels
      render    RGB-D datasets by Warp ray casting
      export-usd  a grasp as a portable USD scene
      view      meshcat viewer (live, or a static --html page)
      run       the main job on a built-in default
    """


# ----------------------------------------------------------------------------------- run
@main.command("run")
@click.option("--out", default="cordex_out", show_default=True, help="Output folder.")
@click.option("--count", default=2, show_default=True, help="Objects per category.")
@click.option("--seed", default=0, show_default=True)
@click.option("--category", "categories", multiple=True, help="Restrict to these categories (repeatable).")
@click.option("--hand", "hands", multiple=True, help="Hands to load (default: all built-in).")
@click.option("--device", default=None, help="Warp device for the batched kernels (default: cuda:0 if present, else cpu).")
@click.option("--newton/--no-newton", default=True, show_default=True, help="Load every written USD file in Newton as a check.")
@click.option("--grasps", default=4, show_default=True, help="Grasps per object and hand to adapt (0: skip).")
@click.option("--iterations", default=200, show_default=True, help="Optimiser iterations.")
@click.option("--views", default=4, show_default=True, help="RGB-D views per object to render (0: skip).")
@click.option("--verify/--no-verify", default=True, show_default=True, help="Verify the adapted grasps in Newton.")
@json_option
def run_cmd(out, count, seed, categories, hands, device, newton, grasps, iterations, views, verify, as_json):
    """Main job: objects of every category, hands, USD assets; contacts, adapted grasps, their
    verification in Newton, grasp scenes and a viewer page per hand; a small RGB-D dataset; then a summary.

    Objects and renders already written for the same seed are kept (resumable).
    """
    from .pipeline import run_default

    t0 = time.time()
    log = (lambda s: None) if as_json else click.echo
    summary = run_default(out, count=count, seed=seed, categories=list(categories) or None,
                          hands=list(hands) or None, device=device, check_newton=newton, grasps=grasps,
                          iterations=iterations, views=views, verify=verify, log=log)
    summary["seconds"] = round(time.time() - t0, 2)
    lines = [f"wrote {summary['objects']['written']} objects, kept {summary['objects']['kept']} "
             f"({len(summary['categories'])} categories) and {len(summary['hands'])} hands to {out}"]
    for h in summary["hands"]:
        lines.append(f"  hand {h['name']:8s} dof {h['dof']:2d}  joints {h['num_joints']:2d}  "
                     f"palm->middle tip {h['palm_to_middle_tip_m']:.3f} m  usd {h['usd']}")
    for c, recs in summary["categories"].items():
        lines.append(f"  {c:13s} {len(recs)} objects  regions {', '.join(recs[0]['regions']) if recs else '-'}")
    if newton:
        lines.append(f"  Newton loaded {summary['newton']['loaded']} USD files ({summary['newton']['bodies']} bodies, {summary['newton']['shapes']} shapes)")
    for a in summary.get("adapt", []):
        lines.append(f"  adapt {a['hand']:8s} {a['grasps']} grasps in {a['seconds']} s: median contact {a['contact_distance_mm']:.1f} mm, "
                     f"penetration {a['penetration_mm']:.1f} mm; {a['scenes']} scenes, viewer {a['view']}")
        if a.get("verify"):
            v = a["verify"]
            lines.append(f"  verify {a['hand']:8s} {v['success']}/{a['grasps']} succeed (stable {v['stable']}, functional "
                         f"{v['functional']}), {v['grasps_per_s']} grasps/s -> {v['out']}")
    if "render" in summary:
        r = summary["render"]
        lines.append(f"  render {r['views']} views ({r['rendered']} new) to {r['out']}")
    lines.append(f"done in {summary['seconds']} s")
    _emit(as_json, summary, "\n".join(lines))


# ----------------------------------------------------------------------------------- hands
@main.group("hands")
def hands_grp():
    """Hand models: list, show, export."""


@hands_grp.command("list")
@json_option
def hands_list(as_json):
    """List the built-in hands."""
    from .hands import list_hands, load_hand

    rows = [{"name": n, "dof": load_hand(n).dof, "description": load_hand(n).description} for n in list_hands()]
    _emit(as_json, {"hands": rows}, "\n".join(f"{r['name']:8s} {r['dof']:2d} DoF  {r['description']}" for r in rows))


_hand_arg = click.argument("name")
_ann_opt = click.option("--annotations", default=None, help="Annotation file for an MJCF/URDF hand.")


@hands_grp.command("show")
@_hand_arg
@_ann_opt
@json_option
def hands_show(name, annotations, as_json):
    """Show a hand: DoF, joints with limits and couplings, fingertips, point counts.

    NAME is a built-in hand, a hand USD file, or an MJCF/URDF file (with --annotations).
    """
    from .hands import load_hand

    h = load_hand(name, annotations)
    s = h.summary()
    lines = [f"{s['name']}: {s['description']}", f"  actuated DoF {s['dof']}, joints {s['num_joints']}, links {s['num_links']}",
             "  joints:"]
    for j in s["joints"]:
        mim = f"  = {j['mimic']['multiplier']:.4g} * {j['mimic']['joint']} + {j['mimic']['offset']:.4g}" if j["mimic"] else ""
        lines.append(f"    {j['name']:22s} [{j['lower']:+.3f}, {j['upper']:+.3f}] {'actuated' if j['actuated'] else 'mimic   '}{mim}")
    lines.append("  fingertips: " + ", ".join(f"{f} ({t['link']})" for f, t in s["fingertips"].items()))
    p = s["points"]
    lines.append(f"  points: {p['contact_candidates']} contact candidates, {p['aux']} auxiliary, "
                 f"{p['self_penetration_spheres']} self-penetration spheres ({p['self_collision_pairs']} pairs)")
    _emit(as_json, s, "\n".join(lines))


@hands_grp.command("export")
@_hand_arg
@click.option("--format", "fmt", type=click.Choice(["usd", "urdf", "mjcf"]), required=True)
@click.option("--out", required=True, help="Output file (.usda for usd, .urdf, .xml for mjcf).")
@_ann_opt
@json_option
def hands_export(name, fmt, out, annotations, as_json):
    """Export a hand as USD, URDF or MJCF (URDF/MJCF get a .cordex.json annotation file beside them)."""
    from .hands import export_hand, load_hand

    written = export_hand(load_hand(name, annotations), fmt, out)
    _emit(as_json, {"hand": name, "format": fmt, "written": written}, "wrote " + ", ".join(written))


# ----------------------------------------------------------------------------------- objects
@main.group("objects")
def objects_grp():
    """Objects: generate categories, import meshes, inspect assets."""


@objects_grp.command("categories")
@json_option
def objects_categories(as_json):
    """List the categories, their designated fingers and every parameter range."""
    from .objects import CATEGORIES, parameter_ranges

    data = {c.name: {"description": c.description, "designated_fingers": list(c.designated_fingers), "density": c.density,
                     "size_range_m": list(c.size_range), "parameters": {k: list(v) for k, v in parameter_ranges(c.name).items()}}
            for c in CATEGORIES.values()}
    lines = []
    for n, d in data.items():
        lines.append(f"{n:13s} fingers {','.join(d['designated_fingers']):20s} {d['description']}")
        for k, v in d["parameters"].items():
            if v[0] != "palette":
                lines.append(f"    {k:24s} {v[0]:.4g} .. {v[1]:.4g} m" if "tilt" not in k else f"    {k:24s} {v[0]:.4g} .. {v[1]:.4g} rad")
    _emit(as_json, {"categories": data}, "\n".join(lines))


@objects_grp.command("generate")
@click.option("--category", required=True, help="One of the nine categories (see `cordex objects categories`).")
@click.option("--count", default=1, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--start", default=0, show_default=True, help="Index of the first object of the seed's stream.")
@click.option("--out", required=True, help="Output folder (one .usda per object).")
@json_option
def objects_generate(category, count, seed, start, out, as_json):
    """Generate COUNT objects of a category (deterministic per seed and index; resumable)."""
    from .objects import generate_batch

    def progress(rec):
        if not as_json:
            click.echo(f"  {rec['status']:7s} {rec['path']}")

    recs = generate_batch(category, count, seed, out, start=start, progress=progress)
    written = sum(r["status"] == "written" for r in recs)
    _emit(as_json, {"category": category, "seed": seed, "out": out, "written": written, "kept": len(recs) - written, "objects": recs},
          f"{category}: wrote {written}, kept {len(recs) - written} objects in {out}")


@objects_grp.command("import")
@click.argument("mesh")
@click.option("--category", required=True)
@click.option("--functional", multiple=True, required=True, help="Region spec, e.g. trigger=box:x0,y0,z0,x1,y1,z1 (repeatable).")
@click.option("--avoid", multiple=True, help="Avoidance region spec (repeatable).")
@click.option("--out", required=True, help="Output .usda file.")
@click.option("--units", default="m", show_default=True, help="Units of the file: m, cm, mm, in, or auto.")
@click.option("--name", default=None, help="Object name (default: the file name).")
@click.option("--fingers", default=None, help="Designated fingers, comma-separated (default: the category's).")
@click.option("--collision", type=click.Choice(["coacd", "hull"]), default="coacd", show_default=True,
              help="Collision geometry: convex decomposition (CoACD) or a single convex hull.")
@json_option
def objects_import(mesh, category, functional, avoid, out, units, name, fingers, collision, as_json):
    """Import a user mesh (OBJ/STL/PLY/GLB/OFF) as a labelled, watertight object asset.

    \b
    Region specs (coordinates in the file's own units and frame):
      [NAME=]box:xmin,ymin,zmin,xmax,ymax,zmax   [NAME=]sphere:x,y,z,r
      [NAME=]plane:nx,ny,nz,d                    [NAME=]faces:0,5,7-12 | faces:FILE
      [NAME=]group:SUBMESH
    """
    from .objects import import_mesh
    from .scenes.object_usd import write_object_usd

    asset = import_mesh(mesh, category, list(functional), list(avoid), units=units, name=name,
                        fingers=fingers.split(",") if fingers else None, collision=collision)
    write_object_usd(asset, out)
    s = asset.summary()
    s.update(out=out, repairs=asset.metadata["repairs"])
    _emit(as_json, s, f"wrote {out}: {s['faces']} faces, regions {', '.join(s['regions'])}, "
                      f"{s['collision_pieces']} collision pieces" + (f"; repaired: {'; '.join(s['repairs'])}" if s["repairs"] else ""))


@objects_grp.command("show")
@click.argument("path")
@json_option
def objects_show(path, as_json):
    """Describe an object USD file (validates it)."""
    from .scenes.object_usd import read_object_usd

    s = read_object_usd(path).summary()
    lines = [f"{s['name']} ({s['category']}): {s['vertices']} vertices, {s['faces']} faces, extent {s['extent_m']} m, {s['mass_kg']} kg",
             f"  designated fingers: {', '.join(s['designated_fingers'])}; {s['collision_pieces']} collision pieces"]
    lines += [f"  {k}: {v['faces']} faces, {v['area_cm2']} cm^2" for k, v in s["regions"].items()]
    _emit(as_json, s, "\n".join(lines))


# ----------------------------------------------------------------------------------- contacts
@main.group("contacts")
def contacts_grp():
    """Contact sets: K candidate contacts per fingertip, in the object frame."""


@contacts_grp.command("from-regions")
@click.argument("object_usd")
@click.option("--out", required=True, help="Output contacts .json file.")
@click.option("--k", default=3, show_default=True, help="Candidates per finger.")
@click.option("--seed", default=0, show_default=True)
@json_option
def contacts_from_regions(object_usd, out, k, seed, as_json):
    """Candidates for the designated fingers from the object's functional region(s)."""
    from .contacts import from_regions
    from .scenes.object_usd import read_object_usd

    cs = from_regions(read_object_usd(object_usd), object_usd, k=k, seed=seed)
    cs.save(out)
    s = {"out": out, "object": cs.object_name, "fingers": {f: len(c["confidence"]) for f, c in cs.fingers.items()}}
    _emit(as_json, s, f"wrote {out}: " + ", ".join(f"{f} ({n} candidates)" for f, n in s["fingers"].items()))


# ----------------------------------------------------------------------------------- adapt
@main.command("adapt")
@click.option("--hand", required=True, help="Built-in hand name or hand file.")
@click.option("--object", "objects", multiple=True, required=True, help="Object USD (repeatable; batched in one launch).")
@click.option("--contacts", "contacts", multiple=True, required=True, help="Contacts file per object, same order.")
@click.option("--num", default=16, show_default=True, help="Grasps per object.")
@click.option("--iterations", default=300, show_default=True)
@click.option("--oversample", default=2, show_default=True, type=click.IntRange(1, 64),
              help="Optimise K x --num grasps per object and keep --num: those whose fingers with targets touch "
                   "(< 2 mm) without interpenetrating (< 1 mm) first, then the lowest energy.")
@click.option("--seed", default=0, show_default=True)
@click.option("--samples", default=2048, show_default=True, help="Object surface samples for the penetration term.")
@click.option("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu).")
@click.option("--annotations", default=None, help="Annotation file for an MJCF/URDF hand.")
@click.option("--out", required=True, help="Output grasp set (.npz).")
@json_option
def adapt_cmd(hand, objects, contacts, num, iterations, oversample, seed, samples, device, annotations, out, as_json):
    """Optimise NUM grasps per object against its contact candidates (physics-informed adaptation)."""
    from .adapt import AdaptConfig, adapt_files

    cfg = AdaptConfig(iterations=iterations, seed=seed, num_samples=samples, oversample=oversample)
    s = adapt_files(hand, list(objects), list(contacts), num, out, device=device, config=cfg, annotations=annotations)
    lines = [f"wrote {s['grasps']} {s['hand']} grasps to {out} in {s['seconds']} s ({s['grasps_per_s']} grasps/s on {s['device']})",
             f"  median contact distance {s['contact_distance_mm']:.2f} mm, penetration {s['penetration_mm']:.2f} mm, "
             f"energy {s['energy_initial']:.2f} -> {s['energy']:.3f}; {100 * s['within_2mm_and_1mm']:.0f}% within 2 mm / 1 mm"]
    lines += [f"  {o['object']}: contact {o['contact_distance_mm']:.2f} mm, penetration {o['penetration_mm']:.2f} mm" for o in s["objects"]]
    _emit(as_json, s, "\n".join(lines))


# ----------------------------------------------------------------------------------- verify
@main.command("verify")
@click.argument("grasps")
@click.option("--out", required=True, help="Results file (.npz); finished batches wait in <out>.parts/ until the end.")
@click.option("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu).")
@click.option("--batch", type=int, default=None, help="Grasps per batch (default: 4096 on a GPU, 8 on the CPU).")
@click.option("--hand", default=None, help="Hand (built-in name or file); must be the grasp set's hand.")
@click.option("--mode", type=click.Choice(["sequence", "parallel"]), default="sequence", show_default=True,
              help="sequence: one world per grasp, pushes in turn; parallel: one world per grasp and direction.")
@click.option("--epsilon", default=0.001, show_default=True, help="Functional tolerance, m.")
@click.option("--max-displacement", default=0.02, show_default=True, help="Stability threshold, m.")
@click.option("--max-rotation", default=None, type=float, help="Optional rotation threshold, degrees.")
@click.option("--max-penetration", default=0.003, show_default=True, type=float,
              help="Initial-penetration threshold, m (both ways; a negative value reports without judging).")
@click.option("--force-scale", default=0.5, show_default=True, help="Push force in N per kg of object mass.")
@click.option("--close-steps", default=100, show_default=True)
@click.option("--push-steps", default=100, show_default=True)
@click.option("--record", default=None, help="Grasp indices to record for playback, comma-separated.")
@click.option("--restart", is_flag=True, help="Discard the finished batches of an earlier run with other settings.")
@json_option
def verify_cmd(grasps, out, device, batch, hand, mode, epsilon, max_displacement, max_rotation, max_penetration, force_scale,
               close_steps, push_steps, record, restart, as_json):
    """Verify a grasp set in a batched Newton simulation: six pushes, functional and avoidance checks."""
    from .verify import VerifyConfig, verify_grasp_set

    try:
        rec = [int(x) for x in record.split(",") if x.strip()] if record else None
    except ValueError:
        raise CordexError(f"--record {record}", "expected comma-separated grasp indices") from None
    cfg = VerifyConfig(mode=mode, functional_epsilon=epsilon, max_displacement=max_displacement,
                       max_rotation_deg=max_rotation, max_penetration=None if max_penetration < 0 else max_penetration, force_scale=force_scale, close_steps=close_steps,
                       push_steps=push_steps)
    t0 = time.perf_counter()

    def progress(k, n, done, total, rate):
        if as_json:
            return
        width = 30
        fill = int(width * done / max(total, 1))
        rate_s = f"{rate:8.1f} grasps/s" if rate else "   (resumed)"
        end = "\r" if sys.stderr.isatty() and k < n else "\n"
        click.echo(f"  [{'#' * fill}{'.' * (width - fill)}] {done}/{total} grasps, batch {k}/{n} {rate_s}  "
                   f"{time.perf_counter() - t0:6.1f} s", err=True, nl=False)
        click.echo(end, err=True, nl=False)

    s = verify_grasp_set(grasps, out, cfg, device=device, batch=batch, hand=hand, record=rec, restart=restart,
                         progress=progress)
    lines = [f"verified {s['grasps']} grasps into {out}: {s['success']} succeed (stable {s['stable']}, functional "
             f"{s['functional']}, avoidance contact {s['avoid_contact']}); {s['grasps_per_s']} grasps/s on {s['device']}"]
    if s["resumed"]:
        lines.append(f"  {s['resumed']} grasps taken from an earlier, interrupted run")
    lines += [f"  recording: {r}" for r in s["recordings"]]
    _emit(as_json, s, "\n".join(lines))


# ----------------------------------------------------------------------------------- render
@main.command("render")
@click.option("--object", "objects", multiple=True, required=True, help="Object USD file or a folder of them (repeatable).")
@click.option("--views", default=16, show_default=True, help="Views per object.")
@click.option("--mode", type=click.Choice(["sphere", "cube"]), default="sphere", show_default=True,
              help="sphere: viewpoints spread on a sphere around each object; cube: the object at a random pose in a 1 m cube.")
@click.option("--width", default=256, show_default=True)
@click.option("--height", default=256, show_default=True)
@click.option("--fov", default=45.0, show_default=True, help="Vertical field of view, degrees.")
@click.option("--noise", type=click.Choice(["none", "stereo", "tof"]), default="none", show_default=True, help="Depth noise model.")
@click.option("--points", default=4096, show_default=True, help="Object points sampled per view.")
@click.option("--sampling", type=click.Choice(["random", "fps"]), default="random", show_default=True,
              help="How the points are picked from the object pixels (both on the device).")
@click.option("--shard-size", default=64, show_default=True)
@click.option("--seed", default=0, show_default=True)
@click.option("--device", default=None)
@click.option("--out", required=True, help="Dataset folder (manifest.json + shard_*.npz).")
@json_option
def render_cmd(objects, views, mode, width, height, fov, noise, points, sampling, shard_size, seed, device, out, as_json):
    """Render RGB-D views (depth, RGB, part masks, normals, point samples) into a resumable dataset."""
    from .render import RenderJob, render_dataset

    paths = []
    for o in objects:
        if os.path.isdir(o):
            found = sorted(os.path.join(o, f) for f in os.listdir(o) if f.endswith((".usd", ".usda", ".usdc")))
            if not found:
                raise CordexError(o, "folder holds no USD files")
            paths += found
        else:
            paths.append(o)

    def progress(k, n, rate):
        if not as_json:
            click.echo(f"  shard {k}/{n}  {rate:.1f} images/s", err=True)

    job = RenderJob(paths, views, width, height, fov, mode, noise, shard_size, points, seed, sampling=sampling)
    s = render_dataset(job, out, device=device, progress=progress)
    _emit(as_json, s, f"{s['views']} views of {len(paths)} objects in {out} ({s['rendered']} rendered, {s['kept']} kept; "
                      f"{s['images_per_s']} images/s on {s['device']})")


# ----------------------------------------------------------------------------------- scenes, viewer
@main.command("export-usd")
@click.option("--hand", required=True, help="Built-in hand name (its USD is written beside the scene) or a hand USD file.")
@click.option("--object", "object_usd", required=True, help="Object USD file.")
@click.option("--grasps", required=True, help="Grasp set (.npz) from `cordex adapt`.")
@click.option("--index", "index", type=int, default=None, help="Grasp to export (default 0).")
@click.option("--all", "all_", is_flag=True, help="Export every grasp; --out is then a folder.")
@click.option("--contacts", default=None, help="Contacts file: candidates added as markers.")
@click.option("--no-camera", is_flag=True)
@click.option("--out", required=True, help="Scene .usda (or a folder with --all).")
@json_option
def export_usd_cmd(hand, object_usd, grasps, index, all_, contacts, no_camera, out, as_json):
    """Export grasps as USD scenes that reference the hand and object assets by relative paths."""
    from .contacts import ContactSet
    from .grasps import load_grasps
    from .hands import export_hand, load_hand
    from .scenes.grasp_scene import write_scene_of_grasp
    from .scenes.object_usd import read_object_usd

    h = load_hand(hand)
    asset = read_object_usd(object_usd)
    meta, arr = load_grasps(grasps)
    if meta.get("hand") != h.name:
        raise CordexError(grasps, f"grasps are for hand '{meta.get('hand')}', not '{h.name}'")
    if arr["q"].shape[1] != h.dof:
        raise CordexError(grasps, f"grasps have {arr['q'].shape[1]} joints, hand '{h.name}' has {h.dof}")
    names = [o["name"] for o in meta["objects"]]
    if asset.name not in names:
        raise CordexError(grasps, f"holds no grasps of object '{asset.name}' (objects: {', '.join(names)})")
    mine = np.nonzero(arr["object_index"] == names.index(asset.name))[0]
    if all_:
        picks = mine
    else:
        i = 0 if index is None else index
        if not (0 <= i < len(arr["q"])) or i not in mine:
            raise CordexError(f"--index {i}", f"not a grasp of '{asset.name}' (valid: {mine.min()}..{mine.max()})")
        picks = np.array([i])
    folder = out if all_ else os.path.dirname(os.path.abspath(out))
    hand_usd = hand
    if not os.path.isfile(hand):
        hand_usd = os.path.join(folder, f"{h.name}.usda")
        if not os.path.exists(hand_usd):
            export_hand(h, "usd", hand_usd)
    markers = None
    if contacts:
        cs = ContactSet.load(contacts)
        markers = {f"candidates_{f}": (c["position"], (0.95, 0.6, 0.1)) for f, c in cs.fingers.items()}
    written = []
    for i in picks:
        path = os.path.join(out, f"grasp_{i:04d}.usda") if all_ else out
        write_scene_of_grasp(path, h, hand_usd, object_usd, arr, int(i), markers, camera=not no_camera)
        written.append(path)
    _emit(as_json, {"written": written, "hand_usd": hand_usd}, f"wrote {len(written)} scene(s): " + ", ".join(written[:3])
          + (" ..." if len(written) > 3 else ""))


@main.command("view")
@click.argument("target")
@click.option("--grasps", default=None, help="Grasp set to show on an object.")
@click.option("--contacts", default=None, help="Contacts file: candidates with their confidences.")
@click.option("--results", default=None, help="Verification results (.npz with 'success'): colours the grasps.")
@click.option("--recording", default=None, help="A recording (.npz: link_pose (T, L, 7), object_pose) to play back.")
@click.option("--index", "indices", type=int, multiple=True, help="Only these grasps (repeatable).")
@click.option("--hand", default=None, help="Hand, where the file does not say.")
@click.option("--html", default=None, help="Write a self-contained static page instead of starting a server.")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address the meshcat server binds to.")
@click.option("--port", type=int, default=None)
@json_option
def view_cmd(target, grasps, contacts, results, recording, indices, hand, html, host, port, as_json):
    """Show an object, a grasp set, a grasp scene or a recording in meshcat (browser).

    TARGET is an object or scene USD, a grasp set (.npz) or a recording (.npz).
    """
    from .viewer import build_view

    view = build_view(target, grasps, contacts, results, recording, list(indices) or None, hand)
    if html:
        view.write_html(html)
        _emit(as_json, {"html": html, "commands": len(view.commands)}, f"wrote {html}")
        return
    vis, url = view.show_live(host, port)
    _emit(as_json, {"url": url, "commands": len(view.commands)}, f"meshcat viewer at {url} (Ctrl-C to quit)")
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
