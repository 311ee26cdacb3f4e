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
from .errors import CordexError, check_output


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
    """Turns CordexError and click's usage errors into one ``error:`` line and exit status 2."""

    def invoke(self, ctx):
        args = [*getattr(ctx, "_protected_args", ()), *ctx.args]  # the command line, to name the command that failed
        try:
            return super().invoke(ctx)
        except CordexError as e:
            click.echo(f"error: {e}", err=True)
            ctx.exit(2)
        except OSError as e:  # a write that failed after the up-front checks: disk full, read-only, no permission
            click.echo(f"error: {_os_error_line(e, _command_of(self, ctx, args))}", err=True)
            ctx.exit(2)
        except Exception as e:
            line = _usd_write_error_line(e, _command_of(self, ctx, args))
            if line is None:  # a programming error: keep its traceback
                raise
            click.echo(f"error: {line}", err=True)
            ctx.exit(2)

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if standalone_mode:
            _native_stdout_to_stderr()
            from .jobs import catch_interrupts

            catch_interrupts()
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.UsageError as e:
            where = f" (see `{e.ctx.command_path} --help`)" if e.ctx is not None else ""
            click.echo(f"error: {_one_line(e.format_message())}{where}", err=True)
            rv = 2
        except click.exceptions.ClickException as e:
            click.echo(f"error: {_one_line(e.format_message())}", err=True)
            rv = e.exit_code
        except click.exceptions.Abort:
            click.echo("error: aborted", err=True)
            rv = 1
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


def _command_of(group, ctx, args) -> str:
    """``cordex objects import``: the (sub)command named by the leading words of ``args``."""
    words, cmd = [ctx.command_path], group
    for a in args:
        sub = cmd.get_command(ctx, a) if isinstance(cmd, click.Group) else None
        if sub is None:
            break
        words.append(a)
        cmd = sub
    return " ".join(words)


def _output_of(path) -> str:
    """The output a temporary file of the atomic writers (``.NAME.tmpPID[.EXT]`` beside it) stands for."""
    import re

    path = os.fsdecode(path)
    m = re.fullmatch(r"\.(.+)\.tmp\d+(\.[A-Za-z0-9]+)?", os.path.basename(path))
    if not m:
        return path
    name = m.group(1) if os.path.splitext(m.group(1))[1] or not m.group(2) else m.group(1) + m.group(2)
    return os.path.join(os.path.dirname(path), name)


def _os_error_line(e: OSError, command: str) -> str:
    """``FILE: what is wrong`` of an OSError (the command where it names no file)."""
    subject = _output_of(e.filename) if e.filename is not None else command
    return f"{subject}: {_one_line(e.strerror or e)}"


# what the USD library (pxr.Tf.ErrorException) says when a file cannot be written
_USD_IO_WORDS = ("No space left on device", "Disk quota exceeded", "Read-only file system", "Permission denied",
                 "File too large", "Input/output error")


def _usd_write_error_line(e: Exception, command: str) -> str | None:
    """``FILE: what is wrong`` of the USD library's error for a file it could not write, else None."""
    if type(e).__name__ != "ErrorException" or not type(e).__module__.startswith("pxr"):
        return None
    import re

    text = str(e)
    why = next((w for w in _USD_IO_WORDS if w in text), None)
    if why is None:
        return None
    m = re.search(r"(?:Could not close|Could not open|Unable to open|Failed to open|Failed to save layer) '?(/[^'\s]+)", text)
    return f"{_output_of(m.group(1)) if m else command}: {why}"


def _native_stdout_to_stderr():
    """Keep stdout for the command's own output: native code writes to file descriptor 1 (MuJoCo Warp's kernels
    print "solver iterations limit reached" with printf), which once put such lines before a ``--json`` document.
    For the rest of the process descriptor 1 is stderr, and Python's ``sys.stdout`` (what ``click.echo`` writes)
    the original stdout. Skipped where stdout is not descriptor 1 (an in-process runner's captured stream)."""
    try:
        if sys.stdout.fileno() != 1:
            return
        sys.stdout.flush()
        keep = os.dup(1)
        os.dup2(2, 1)
    except (AttributeError, OSError, ValueError):  # no descriptor, or stderr closed: leave stdout as it is
        return
    sys.stdout = os.fdopen(keep, "w", buffering=1, encoding=sys.stdout.encoding or "utf-8", errors="replace", closefd=True)


def _warn(message: str):
    click.echo(f"warning: {message}", err=True)


def _one_line(text: str) -> str:
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


json_option = click.option("--json", "as_json", is_flag=True, help="Print a machine-readable JSON summary.")
set_option = click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE",
                          help="Any setting, e.g. --set adapt.iterations=100 (repeatable; `cordex settings` lists them).")
restart_option = click.option("--restart", is_flag=True, help="Discard the recorded work of an earlier run with other settings.")
device_option = click.option("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu).")


def executor_options(fn):
    fn = click.option("--workers", type=click.IntRange(1, 1024), default=None,
                      help="Worker processes with --executor processes (default: one per core).")(fn)
    fn = click.option("--address", default=None, help="Ray cluster head HOST:PORT (or 'auto'), with --executor ray.")(fn)
    from .jobs import ExecutorKind

    return click.option("--executor", type=click.Choice([e.value for e in ExecutorKind]), default="local", show_default=True,
                        help="Run the shards here one after the other, in worker processes of this machine, or as tasks on "
                             "a Ray cluster.")(fn)


def _quiet_stdout():
    """While a stage works, anything printed (Ray's messages about dead workers, library chatter) goes
    to stderr: stdout carries the summary alone, so ``--json`` output parses."""
    import contextlib

    return contextlib.redirect_stdout(sys.stderr)


def _progress(as_json: bool):
    from .jobs import tqdm_progress

    return None if as_json else tqdm_progress


def _config(cls, kwargs: dict, sets, rename=None):
    """A stage config from the options the user gave and ``--set SECTION.KEY=VALUE`` of its section."""
    from .config import build, parse_sets, values_of

    parsed = parse_sets(sets)
    section = cls.SECTION
    other = sorted(set(parsed) - {section})
    if other:
        raise CordexError(f"--set {other[0]}.…", f"this command takes settings of '{section}' only")
    values, labels = values_of(kwargs, cls, rename)
    return build(cls, values, parsed.get(section), labels)


def _settings_options(module: str, name: str):
    """A decorator adding the click options of the settings class ``cordex_warp.<module>.<name>``."""

    def deco(fn):
        import importlib

        from .config import click_options

        return click_options(getattr(importlib.import_module(f".{module}", __package__), name))(fn)

    return deco


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="cordex")
def main():
    """cordex-warp: functional dexterous grasps from one demonstration (CorDex on Warp/Newton).

    \b
    Stages so far:
      objects   generate the nine categories, import your own meshes (USD assets)
      hands     built-in Shadow / Inspire hands, any MJCF/URDF hand, export
      demo      built-in demonstrations, ingest of a recorded one (scale, fingertip contacts)
      transfer  a demo's contacts carried to new objects (2D matching, 3D clustering)
      contacts  candidate contacts from labelled regions (the oracle)
      adapt     batched grasp optimisation in Warp kernels
      verify    batched Newton verification under six pushes
      render    RGB-D datasets by Warp ray casting
      export-usd  a grasp as a portable USD scene
      view      meshcat viewer (live, or a static --html page)
      run       the main job over a run directory (resumable); status shows its progress
      settings  every setting of every stage, with its default
    """


# ----------------------------------------------------------------------------------- run
def _run_options(fn):
    from .adapt import AdaptConfig
    from .config import click_options
    from .objects import ObjectsConfig
    from .pipeline import RunConfig
    from .render import RenderConfig

    for deco in (click_options(RenderConfig, only=["views"]), click_options(AdaptConfig, only=["num", "iterations"],
                                                                             rename={"num": "--grasps"}),
                 click_options(RunConfig), click_options(ObjectsConfig, only=["count"])):
        fn = deco(fn)
    return fn


@main.command("run")
@click.option("--out", default="cordex_out", show_default=True, help="The run directory (created, or resumed).")
@_run_options
@click.option("--seed", type=int, default=None,
              help="Seed of every stage (objects, split, demo, contacts, transfer, adapt, verify, render). [default: 0]")
@click.option("--category", "categories", multiple=True, help="Restrict to these categories (repeatable).")
@click.option("--hand", "hands", multiple=True, help="Hands (repeatable; default: every built-in hand).")
@set_option
@restart_option
@click.option("--from", "from_stage", default=None, metavar="STAGE",
              help="Redo this stage and every stage that depends on it (hands, objects, check, split, demos, contacts, "
                   "adapt, verify, scenes, render).")
@device_option
@executor_options
@json_option
def run_cmd(out, seed, categories, hands, sets, restart, from_stage, device, executor, address, workers, as_json, **opts):
    """Main job over a run directory: objects of every category, hands, USD assets; contacts,
    adapted grasps, their verification in Newton, a scene of each object's best verified grasp and a
    viewer page per hand; RGB-D views of every object; then a summary.

    Re-running resumes every stage where it stopped; other settings are refused unless --restart
    or --from STAGE. `cordex status DIR` shows the progress.
    """
    from .config import parse_sets, values_of
    from .jobs import make_executor
    from .pipeline import SECTIONS, RunSettings, run_pipeline

    parsed = parse_sets(sets)
    values, labels = {}, {}
    for name, cls in SECTIONS.items():
        v, lab = values_of(opts, cls, {"num": "--grasps"} if name == "adapt" else None)
        values[name], labels[name] = v, lab
    if seed is not None:
        for name in ("objects", "split", "demo", "contacts", "transfer", "adapt", "verify", "render"):
            values[name]["seed"], labels[name]["seed"] = seed, "--seed"
    if categories:
        values["objects"]["categories"], labels["objects"]["categories"] = tuple(categories), "--category"
    if hands:
        values["run"]["hands"], labels["run"]["hands"] = tuple(hands), "--hand"
    settings = RunSettings.build(values, parsed, labels)
    check_output(out, "folder")
    log = (lambda s: None) if as_json else (lambda s: click.echo(s, err=True))
    with _quiet_stdout():
        summary = run_pipeline(out, settings, device=device, executor=make_executor(executor, address, workers, device),
                               progress=_progress(as_json), restart=restart, from_stage=from_stage, log=log)
    lines = [f"run {out}: {summary['objects']['count']} objects ({summary['objects']['written']} written, "
             f"{summary['objects']['kept']} kept) of {len(summary['categories'])} categories, {len(summary['hands'])} hands"]
    for h in summary["hands"]:
        lines.append(f"  hand {h['name']:8s} dof {h['dof']:2d}  joints {h['num_joints']:2d}  "
                     f"palm->middle tip {h['palm_to_middle_tip_m']:.3f} m  usd {h['usd']}")
    for c, recs in summary["categories"].items():
        splits = {k: sum(r["split"] == k for r in recs) for k in ("train", "val", "test")}
        lines.append(f"  {c:13s} {len(recs)} objects (train {splits['train']}, val {splits['val']}, test {splits['test']})  "
                     f"regions {', '.join(recs[0]['regions']) if recs else '-'}")
    if "newton" in summary:
        n = summary["newton"]
        lines.append(f"  Newton loaded {n['loaded']} USD files ({n['bodies']} bodies, {n['shapes']} shapes)")
    for a in summary.get("adapt", []):
        lines.append(f"  adapt  {a['hand']:8s} {a['grasps']} grasps: median contact {_mm(a['contact_distance_mm'])}, target "
                     f"{_mm(a['target_distance_mm'])}, penetration {_mm(a['penetration_mm'])}; "
                     f"{100 * (a['within_2mm_and_1mm'] or 0):.0f}% touch without interpenetrating")
        if a.get("verify"):
            v = a["verify"]
            lines.append(f"  verify {a['hand']:8s} {v['success']}/{v['grasps']} succeed (stable {v['stable']}, functional "
                         f"{v['functional']}, avoidance contact {v['avoid_contact']}"
                         + (f", {v['ejected']} ejected" if v["ejected"] else "")
                         + (f", {v['second_opinion_rejected']} not held in MuJoCo C" if v.get("second_opinion_rejected") else "")
                         + (f", {v['overflowed']} overflowed a contact buffer" if v.get("overflowed") else "") + ")")
        if "scenes" in a:
            lines.append(f"  scenes {a['hand']:8s} {a['scenes']} (best verified grasp of {a['scenes_verified']}); viewer {a['view']}")
    if "render" in summary:
        r = summary["render"]
        lines.append(f"  render {r['views']} views ({r['rendered']} new) in {r['out']}")
    for name, st in summary["stages"].items():
        if st["ran"]:
            rate = f", {st['rate']} {st['unit']}/s" if st["rate"] else ""
            lines.append(f"  stage {name:9s} {st['ran']} shards run ({st['reused']} kept{', %d redone' % st['redone'] if st['redone'] else ''}) "
                         f"in {st['seconds']} s{rate}")
    lines.append(f"done in {summary['seconds']} s")
    _emit(as_json, summary, "\n".join(lines))


def _mm(v) -> str:
    return "-" if v is None else f"{v:.1f} mm"


@main.command("status")
@click.argument("run_dir")
@json_option
def status_cmd(run_dir, as_json):
    """Progress of a run directory: each stage's status, shards done / total, items, time."""
    from .pipeline import run_status

    s = run_status(run_dir)
    lines = [f"{run_dir}: run format {s['version']}, cordex {s['cordex_version']}, created {s['created']}",
             f"  hands: {', '.join(s['hands']) or '-'}; objects: {s['objects']}"]
    for c, v in sorted(s["categories"].items()):
        lines.append(f"    {c:13s} {v['objects']:4d}  (train {v['train']}, val {v['val']}, test {v['test']})")
    lines.append(f"  {'stage':9s} {'status':8s} {'shards':>11s} {'items':>12s} {'seconds':>9s}  settings")
    for st in s["stages"]:
        shards = f"{st['shards_done']}/{st['shards_total'] if st['shards_total'] is not None else '?'}"
        items = f"{st['items_total']} {st['unit']}" if st["items_total"] is not None else "-"
        lines.append(f"  {st['stage']:9s} {st['status']:8s} {shards:>11s} {items:>12s} {st['seconds']:9.1f}  {st['settings_hash']}")
    _emit(as_json, s, "\n".join(lines))


@main.command("settings")
@click.argument("section", required=False)
@json_option
def settings_cmd(section, as_json):
    """Every setting of every stage (or of SECTION) with its default, for --set SECTION.KEY=VALUE."""
    from .config import settable
    from .pipeline import SECTIONS

    sections = dict(SECTIONS)
    if section is None or section in LEARNER_SECTIONS:
        sections.update(_learner_sections())  # the learner's (imports torch)
    if section is not None and section not in sections:
        raise CordexError(f"section '{section}'", f"unknown (sections: {', '.join(list(SECTIONS) + list(LEARNER_SECTIONS))})")
    data = {name: [{"key": k, "default": d, "help": h} for k, h, d in settable(cls)]
            for name, cls in sections.items() if section in (None, name)}
    lines = []
    for name, rows in data.items():
        lines.append(f"{name}:")
        lines += [f"  {name}.{r['key']:22s} {json.dumps(r['default']):>24s}  {r['help']}" for r in rows]
    _emit(as_json, data, "\n".join(lines))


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
    if s["squeeze_held"]:
        lines.append("  closing joints the verifier's squeeze holds (they move the pads sideways): " + ", ".join(s["squeeze_held"]))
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

    check_output(out, "file", {"usd": (".usda", ".usd", ".usdc"), "urdf": (".urdf",), "mjcf": (".xml", ".mjcf")}[fmt])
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
@_settings_options("objects", "ObjectsConfig")
@click.option("--out", required=True, help="Output folder (one .usda per object; job.json records them).")
@restart_option
@executor_options
@json_option
def objects_generate(category, out, restart, executor, address, workers, as_json, **opts):
    """Generate COUNT objects of a category (deterministic per seed and index; resumable)."""
    from .jobs import make_executor
    from .objects import ObjectsConfig, generate_batch

    cfg = _config(ObjectsConfig, opts, ())
    check_output(out, "folder")
    with _quiet_stdout():
        recs = generate_batch(category, cfg.count, cfg.seed, out, start=cfg.start, progress=_progress(as_json),
                              executor=make_executor(executor, address, workers), restart=restart)
    written = sum(r["status"] == "written" for r in recs)
    _emit(as_json, {"category": category, "seed": cfg.seed, "out": out, "written": written, "kept": len(recs) - written, "objects": recs},
          f"{category}: wrote {written}, kept {len(recs) - written} objects in {out}")


@objects_grp.command("import")
@click.argument("mesh")
@click.option("--category", required=True)
@click.option("--functional", multiple=True, required=True, help="Region spec, e.g. trigger=box:x0,y0,z0,x1,y1,z1 (repeatable).")
@click.option("--avoid", multiple=True, help="Avoidance region spec (repeatable).")
@click.option("--out", required=True, help="Output .usda file.")
@click.option("--units", default="m", show_default=True,
              help="Units of the file: m, cm, mm, in, or auto (the unit under which the object, after --scale, has a "
                   "plausible size for its category; the summary says which and why).")
@click.option("--scale", type=float, default=1.0, show_default=True, metavar="FACTOR",
              help="Multiply the mesh by FACTOR after converting --units to metres: size in m = size in the file x "
                   "metres per unit x FACTOR. Region specs are not scaled (they are in the file's coordinates).")
@click.option("--size-check/--no-size-check", default=True, show_default=True,
              help="Refuse an object whose largest extent (after --units and --scale) is outside 0.5x-2x of its "
                   "category's size range (`cordex objects categories --json`: size_range_m).")
@click.option("--name", default=None, help="Object name (default: the file name).")
@click.option("--fingers", default=None, help="Designated fingers, comma-separated (default: the category's).")
@click.option("--collision", type=click.Choice(["coacd", "hull"]), default="coacd", show_default=True,
              help="Collision geometry: convex decomposition (CoACD) or a single convex hull.")
@json_option
def objects_import(mesh, category, functional, avoid, out, units, scale, size_check, name, fingers, collision, as_json):
    """Import a user mesh (OBJ/STL/PLY/GLB/OFF) as a labelled, watertight object asset.

    \b
    Region specs (coordinates in the file's own units and frame, before --units and --scale):
      [NAME=]box:xmin,ymin,zmin,xmax,ymax,zmax   [NAME=]sphere:x,y,z,r
      [NAME=]plane:nx,ny,nz,d                    [NAME=]faces:0,5,7-12 | faces:FILE
      [NAME=]group:SUBMESH

    \b
    Order: the file's coordinates x metres per --units unit, then x --scale FACTOR.
    A mesh of several closed pieces that overlap (e.g. a V-HACD collision file) is replaced by
    their watertight union, so mass and inertia count overlaps once; pieces that do not touch
    are kept, with a warning.
    """
    from .objects import import_mesh
    from .scenes.object_usd import write_object_usd

    check_output(out, "file", (".usda", ".usd", ".usdc"))
    asset = import_mesh(mesh, category, list(functional), list(avoid), units=units, name=name,
                        fingers=fingers.split(",") if fingers else None, collision=collision, scale=scale,
                        size_check=size_check)
    write_object_usd(asset, out)
    md = asset.metadata
    s = asset.summary()
    s.update(out=out, units=md["units"], units_reason=md["units_reason"], scale=md["user_scale"],
             metres_per_file_unit=md["scale"], size_check=md["size_check"], components=md["components"],
             repairs=md["repairs"], warnings=md["warnings"])
    ext = " x ".join(f"{x:.4g}" for x in s["extent_m"])
    _emit(as_json, s, f"wrote {out}: {s['faces']} faces, regions {', '.join(s['regions'])}, "
                      f"{s['collision_pieces']} collision pieces" + (f"; repaired: {'; '.join(s['repairs'])}" if s["repairs"] else "")
                      + f"\n  units: \"{s['units']}\" ({s['units_reason']}), scale {s['scale']:g}: extent {ext} m, "
                        f"mass {s['mass_kg']:g} kg")
    if not as_json:
        for w in s["warnings"]:
            _warn(w)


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
@_settings_options("contacts", "ContactsConfig")
@set_option
@json_option
def contacts_from_regions(object_usd, out, sets, as_json, **opts):
    """Candidates for the designated fingers from the object's functional region(s)."""
    from .contacts import ContactsConfig, from_regions
    from .scenes.object_usd import read_object_usd

    cfg = _config(ContactsConfig, opts, sets)
    check_output(out, "file", (".json",), inputs=(object_usd,))
    cs = from_regions(read_object_usd(object_usd), object_usd, k=cfg.k, seed=cfg.seed, samples=cfg.samples, spacing=cfg.spacing)
    cs.save(out)
    s = {"out": out, "object": cs.object_name, "fingers": {f: len(c["confidence"]) for f, c in cs.fingers.items()}}
    _emit(as_json, s, f"wrote {out}: " + ", ".join(f"{f} ({n} candidates)" for f, n in s["fingers"].items()))


# ----------------------------------------------------------------------------------- demo, transfer
@main.group("demo")
def demo_grp():
    """Demonstrations: the built-in ones, and ingest (scale and fingertip contacts) of any demo folder."""


def _demo_options(only=None, exclude=()):
    def deco(fn):
        from .config import click_options
        from .demo import DemoConfig

        return click_options(DemoConfig, only=only, exclude=exclude)(fn)

    return deco


@demo_grp.command("make")
@click.option("--category", required=True, help="One of the nine categories.")
@click.option("--out", required=True, help="Demo folder to write.")
@_demo_options(exclude=("contact_distance",))
@device_option
@json_option
def demo_make(category, out, device, as_json, **opts):
    """Write the built-in demonstration of a category: frames, masks, a point cloud at a wrong
    scale, noisy fingertip keypoints, and (for scoring only) the authored truth."""
    from .demo import DemoConfig, make_demo
    from .objects import resolve_category

    cfg = _config(DemoConfig, opts, ())
    resolve_category(category)
    check_output(out, "folder")
    if os.path.isdir(out) and os.listdir(out):
        raise CordexError(out, "exists and is not empty; pick a new folder")
    s = make_demo(category, out, frames=cfg.frames, width=cfg.size, height=cfg.size, seed=cfg.seed, tip_noise=cfg.tip_noise,
                  device=device)
    _emit(as_json, s, f"wrote the {s['category']} demo to {out}: {s['frames']} frames of {s['object']}, "
                      f"contacts of {', '.join(s['fingers'])}")


@demo_grp.command("ingest")
@click.argument("demo")
@_demo_options(only=("contact_distance",))
@json_option
def demo_ingest(demo, as_json, **opts):
    """Recover a demo's scale and its fingertip contacts (writes DEMO/ingested.json)."""
    from .demo import DemoConfig, ingest

    cfg = _config(DemoConfig, opts, ())
    d = ingest(demo, cfg.contact_distance)
    s = d.to_json()
    s.pop("cam_pose")
    s["out"] = os.path.join(demo, "ingested.json")
    lines = [f"{demo}: scale {d.scale:.5g} m per unit (fingertips a median {1000 * d.residual:.1f} mm from the object) -> {s['out']}"]
    lines += [f"  {f:7s} contact at {np.round(c['position'], 4).tolist()}, fingertip {1000 * c['tip_distance']:.1f} mm off, "
              f"visible in {len(c['frames'])} frames" for f, c in d.contacts.items()]
    _emit(as_json, s, "\n".join(lines))



@main.command("transfer")
@click.option("--demo", "demo", required=True, help="Demo folder (ingested first if needed).")
@click.option("--object", "objects", multiple=True, required=True, help="Object USD file or a folder of them (repeatable).")
@click.option("--out", required=True, help="Folder of contacts files (<object id>.json), resumable.")
@_settings_options("transfer", "TransferConfig")
@set_option
@device_option
@restart_option
@executor_options
@json_option
def transfer_cmd(demo, objects, out, sets, device, restart, executor, address, workers, as_json, **opts):
    """Carry the demo's fingertip contacts to new objects (2D matching against renders, back-projection,
    3D clustering): K candidates per fingertip with confidences, a contacts file per object."""
    from .jobs import make_executor
    from .transfer import TransferConfig, transfer_files

    cfg = _config(TransferConfig, opts, sets)
    paths = _usd_files(objects)
    check_output(out, "folder", inputs=(demo, *paths))
    with _quiet_stdout():
        s = transfer_files(demo, paths, out, cfg, device=device, executor=make_executor(executor, address, workers, device),
                           progress=_progress(as_json), restart=restart)
    lines = [f"transferred {demo} to {len(s['objects'])} objects in {out} ({s['transferred']} new, {s['kept']} kept; "
             f"{s['objects_per_s']} objects/s, matcher {s['matcher']})"]
    for o in s["objects"]:
        miss = f"; missing {', '.join(o['missing'])}" if o.get("missing") else ""
        miss += f"; single-point candidates (no cluster) for {', '.join(o['unclustered'])}" if o.get("unclustered") else ""
        lines.append(f"  {o['id']}: " + ", ".join(f"{f} {n}" for f, n in o["fingers"].items()) + miss)
    _emit(as_json, s, "\n".join(lines))


def _usd_files(objects) -> list[str]:
    """Object paths, folders expanded to the USD files in them."""
    paths = []
    for o in objects:
        if os.path.isdir(o):
            found = sorted(os.path.join(o, f) for f in os.listdir(o) if f.endswith((".usd", ".usda", ".usdc")))
            if not found:
                raise CordexError(o, "folder holds no USD files")
            paths += found
        else:
            paths.append(o)
    return paths


# ----------------------------------------------------------------------------------- adapt

@main.command("adapt")
@click.option("--hand", required=True, help="Built-in hand name or hand file.")
@click.option("--object", "objects", multiple=True, required=True, help="Object USD (repeatable; batched in one launch).")
@click.option("--contacts", "contacts", multiple=True, required=True, help="Contacts file per object, same order.")
@_settings_options("adapt", "AdaptConfig")
@set_option
@device_option
@click.option("--annotations", default=None, help="Annotation file for an MJCF/URDF hand.")
@click.option("--out", required=True, help="Output grasp set (.npz); finished groups wait in <out>.parts/ until the end.")
@restart_option
@executor_options
@json_option
def adapt_cmd(hand, objects, contacts, sets, device, annotations, out, restart, executor, address, workers, as_json, **opts):
    """Optimise NUM grasps per object against its contact candidates (physics-informed adaptation)."""
    from .adapt import AdaptConfig, adapt_files
    from .jobs import make_executor

    cfg = _config(AdaptConfig, opts, sets)
    check_output(out, "file", (".npz",), inputs=(*objects, *contacts))
    with _quiet_stdout():
        s = adapt_files(hand, list(objects), list(contacts), None, out, device=device, config=cfg, annotations=annotations,
                        executor=make_executor(executor, address, workers, device), progress=_progress(as_json), restart=restart)
    lines = [f"wrote {s['grasps']} {s['hand']} grasps to {out} in {s['seconds']} s ({s['grasps_per_s']} grasps/s on {s['device']})",
             f"  median contact distance {_mm(s['contact_distance_mm'])}, target distance {_mm(s['target_distance_mm'])}, "
             f"penetration {_mm(s['penetration_mm'])}, energy {s['energy_initial']:.2f} -> {s['energy']:.3f}; "
             f"{100 * s['within_2mm_and_1mm']:.0f}% within 2 mm / 1 mm"]
    lines += [f"  {o['object']}: contact {_mm(o['contact_distance_mm'])}, target {_mm(o['target_distance_mm'])}, "
              f"penetration {_mm(o['penetration_mm'])}" for o in s["objects"]]
    if s["resumed_groups"]:
        lines.append(f"  {s['resumed_groups']} object groups taken from an earlier, interrupted run")
    _emit(as_json, s, "\n".join(lines))


# ----------------------------------------------------------------------------------- verify

@main.command("verify")
@click.argument("grasps")
@click.option("--out", required=True, help="Results file (.npz); finished batches wait in <out>.parts/ until the end.")
@_settings_options("verify", "VerifyConfig")
@set_option
@device_option
@click.option("--hand", default=None, help="Hand (built-in name or file); must be the grasp set's hand.")
@click.option("--record", default=None, help="Grasp indices to record for playback, comma-separated.")
@click.option("--clamp", is_flag=True, help="Clamp joint values outside the hand's limits (with a warning) instead of refusing.")
@restart_option
@executor_options
@json_option
def verify_cmd(grasps, out, sets, device, hand, record, clamp, restart, executor, address, workers, as_json, **opts):
    """Verify a grasp set in a batched Newton simulation: six pushes, functional and avoidance checks."""
    from .jobs import make_executor
    from .verify import VerifyConfig, describe_ejections, verify_grasp_set

    try:
        rec = [int(x) for x in record.split(",") if x.strip()] if record else None
    except ValueError:
        raise CordexError(f"--record {record}", "expected comma-separated grasp indices") from None
    cfg = _config(VerifyConfig, opts, sets)
    check_output(out, "file", (".npz",), inputs=(grasps,))
    with _quiet_stdout():
        s = verify_grasp_set(grasps, out, cfg, device=device, hand=hand, record=rec, restart=restart,
                             progress=_progress(as_json), executor=make_executor(executor, address, workers, device), clamp=clamp, warn=_warn)
    lines = [f"verified {s['grasps']} grasps into {out}: {s['success']} succeed (stable {s['stable']}, functional "
             f"{s['functional']}, avoidance contact {s['avoid_contact']}); {s['grasps_per_s']} grasps/s on {s['device']}"]
    if s["ejected"]:
        lines.append(f"  {describe_ejections(s['ejected'], s['ejection_bound_m'])}")
    if s.get("second_opinion_rejected"):
        lines.append(f"  {s['second_opinion_rejected']} grasps the batch held failed the second opinion (not held in MuJoCo C)")
    if s.get("overflowed"):
        lines.append(f"  {s['overflowed']} grasps failed because their simulation overflowed a contact or constraint buffer "
                     "(raise verify.contacts_per_world, constraints_per_world or pipeline_contacts_per_world with --set)")
    if s["resumed"]:
        lines.append(f"  {s['resumed']} grasps taken from an earlier, interrupted run")
    lines += [f"  recording: {r}" for r in s["recordings"]]
    _emit(as_json, s, "\n".join(lines))


# ----------------------------------------------------------------------------------- render

@main.command("render")
@click.option("--object", "objects", multiple=True, required=True, help="Object USD file or a folder of them (repeatable).")
@_settings_options("render", "RenderConfig")
@set_option
@device_option
@click.option("--out", required=True, help="Dataset folder (manifest.json + <object id>/views_*.npz).")
@restart_option
@executor_options
@json_option
def render_cmd(objects, sets, device, out, restart, executor, address, workers, as_json, **opts):
    """Render RGB-D views (depth, RGB, part masks, normals, point samples) into a resumable dataset."""
    from .jobs import make_executor
    from .render import RenderConfig, render_dataset

    cfg = _config(RenderConfig, opts, sets)
    paths = _usd_files(objects)
    check_output(out, "folder", inputs=paths)
    with _quiet_stdout():
        s = render_dataset(paths, out, cfg, device=device, progress=_progress(as_json), executor=make_executor(executor, address, workers, device),
                           restart=restart)
    _emit(as_json, s, f"{s['views']} views of {len(paths)} objects in {out} ({s['rendered']} rendered, {s['kept']} kept; "
                      f"{s['images_per_s']} images/s on {s['device']})")


# ----------------------------------------------------------------------------------- scenes, viewer
@main.command("export-usd")
@click.option("--hand", required=True, help="Built-in hand name (its USD is written beside the scene) or a hand USD file.")
@click.option("--object", "object_usd", required=True, help="Object USD file.")
@click.option("--grasps", required=True, help="Grasp set (.npz) from `cordex adapt`.")
@click.option("--index", "index", type=click.IntRange(min=0), default=None, help="Grasp to export (default: the object's first).")
@click.option("--all", "all_", is_flag=True, help="Export every grasp; --out is then a folder.")
@click.option("--contacts", default=None, help="Contacts file: candidates added as markers.")
@click.option("--clamp", is_flag=True, help="Clamp joint values outside the hand's limits (with a warning) instead of refusing.")
@click.option("--no-camera", is_flag=True)
@click.option("--out", required=True, help="Scene .usda (or a folder with --all).")
@json_option
def export_usd_cmd(hand, object_usd, grasps, index, all_, contacts, clamp, no_camera, out, as_json):
    """Export grasps as USD scenes that reference the hand and object assets by relative paths."""
    from .contacts import ContactSet
    from .grasps import GraspSet
    from .hands import export_hand, load_hand
    from .scenes.grasp_scene import write_scene_of_grasp
    from .scenes.object_usd import read_object_usd

    check_output(out, "folder" if all_ else "file", () if all_ else (".usda", ".usd", ".usdc"),
                 inputs=(object_usd, grasps, hand, contacts))
    h = load_hand(hand)
    asset = read_object_usd(object_usd)
    gs = GraspSet.load(grasps)
    meta, arr = gs.meta, dict(gs.arrays)
    if meta.get("hand") != h.name:
        raise CordexError(grasps, f"grasps are for hand '{meta.get('hand')}', not '{h.name}'")
    if arr["q"].shape[1] != h.dof:
        raise CordexError(grasps, f"grasps have {arr['q'].shape[1]} joints, hand '{h.name}' has {h.dof}")
    if len(gs) == 0:
        raise CordexError(grasps, "holds no grasps")
    ids = gs.object_ids
    mine = gs.of_object(asset.name) if asset.name in ids else []
    if len(mine) == 0:
        raise CordexError(grasps, f"holds no grasps of object '{asset.name}' (objects: {', '.join(ids)})")
    if all_:
        picks = mine
    else:
        i = int(mine[0]) if index is None else index
        if i not in mine:
            raise CordexError(f"--index {i}", f"not a grasp of '{asset.name}' (its grasps: {', '.join(map(str, mine[:12]))}"
                                              f"{' ...' if len(mine) > 12 else ''})")
        picks = np.array([i])
    checked = gs.select(picks).within_limits(h, grasps, clamp, _warn)  # the exported grasps, within limits
    arr = {k: np.array(v) for k, v in arr.items()}
    arr["q"][picks], arr["q_full"][picks] = checked.arrays["q"], checked.arrays["q_full"]
    arr["root_quat"] = arr["root_quat"] / np.linalg.norm(arr["root_quat"], axis=1, keepdims=True)
    markers = None
    if contacts:
        cs = ContactSet.load(contacts).check_object(asset.name, contacts)
        markers = {f"candidates_{f}": (c["position"], (0.95, 0.6, 0.1)) for f, c in cs.fingers.items()}
    folder = out if all_ else os.path.dirname(os.path.abspath(out))
    hand_usd = hand
    if not os.path.isfile(hand):
        hand_usd = os.path.join(folder, f"{h.name}.usda")
        if not os.path.exists(hand_usd):
            export_hand(h, "usd", hand_usd)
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
@click.option("--results", default=None, help="Verification results of the grasp set (cordex verify): colours the grasps.")
@click.option("--recording", default=None, help="A recording (.npz: link_pose (T, L, 7), object_pose) to play back.")
@click.option("--index", "indices", type=int, multiple=True, help="Only these grasps (repeatable).")
@click.option("--hand", default=None, help="Hand, where the file does not say.")
@click.option("--html", default=None, help="Write a self-contained static page instead of starting a server.")
@click.option("--host", default="127.0.0.1", show_default=True, help="Address the meshcat server binds to.")
@click.option("--port", type=click.IntRange(1, 65535), default=None)
@click.option("--clamp", is_flag=True, help="Clamp joint values outside the hand's limits (with a warning) instead of refusing.")
@json_option
def view_cmd(target, grasps, contacts, results, recording, indices, hand, html, host, port, clamp, as_json):
    """Show an object, a grasp set, a grasp scene or a recording in meshcat (browser).

    TARGET is an object or scene USD, a grasp set (.npz) or a recording (.npz).
    """
    import signal

    from .viewer import build_view

    if html:
        check_output(html, "file", (".html", ".htm"), inputs=(target, grasps, contacts, results, recording))
    view = build_view(target, grasps, contacts, results, recording, list(indices) or None, hand, clamp, _warn)
    if html:
        view.write_html(html)
        _emit(as_json, {"html": html, "commands": len(view.commands)}, f"wrote {html}")
        return
    def stop(*_):
        raise KeyboardInterrupt

    # Ctrl-C (SIGINT) and SIGTERM end it, also where SIGINT came ignored (a background job of a shell without job
    # control starts so, and Python then leaves it ignored)
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)  # the servers end with us at exit (atexit)
    try:
        with _quiet_stdout():  # meshcat prints its own URL line
            vis, url = view.show_live(host, port)
        _emit(as_json, {"url": url, "commands": len(view.commands)}, f"meshcat viewer at {url} (Ctrl-C to quit)")
        sys.stdout.flush()  # the URL now, also through a pipe
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass


# ----------------------------------------------------------------------------------- crosscheck

@main.command("crosscheck")
@click.argument("results")
@click.option("--grasps", default=None, help="The results' grasp set (default: the one the results file records).")
@_settings_options("crosscheck", "CrosscheckConfig")
@set_option
@device_option
@click.option("--hand", default=None, help="Hand (built-in name or file), where the grasp set's is not built in.")
@json_option
def crosscheck_cmd(results, grasps, sets, device, hand, as_json, **opts):
    """Re-simulate a sample of verified grasps in MuJoCo C (its own contacts) and compare the stable and success verdicts."""
    from .crosscheck import CrosscheckConfig, crosscheck, format_report

    cfg = _config(CrosscheckConfig, opts, sets)
    log = None if as_json else (lambda line: click.echo(f"  {line}", err=True))
    with _quiet_stdout():
        s = crosscheck(results, grasps, config=cfg, device=device, hand=hand, log=log)
    _emit(as_json, s, format_report(s))


# ----------------------------------------------------------------------------------- snapshot

@main.command("snapshot")
@click.argument("grasps", nargs=-1, required=True)
@click.option("--results", multiple=True, help="Verification results of each grasp set, in order (colours the hand by verdict).")
@click.option("--index", "indices", multiple=True, type=int, help="Grasp indices across the sets in order (repeatable; default: "
              "the first or best --max-grasps).")
@click.option("--out", required=True, help="Contact sheet (.png).")
@_settings_options("snapshot", "SnapshotConfig")
@set_option
@device_option
@json_option
def snapshot_cmd(grasps, results, indices, out, sets, device, as_json, **opts):
    """Pictures of grasps rendered headlessly (hand on object, coloured by the verdict) as one PNG contact sheet."""
    from .snapshot import SnapshotConfig, write_contact_sheet

    cfg = _config(SnapshotConfig, opts, sets)
    if results and len(results) != len(grasps):
        raise CordexError("--results", f"give one results file per grasp set ({len(grasps)}), or none")
    with _quiet_stdout():
        s = write_contact_sheet(list(grasps), out, list(results) or None, list(indices) or None, config=cfg, device=device)
    verdicts = ", ".join(f"{n} {k}" for k, n in s["verdicts"].items())
    _emit(as_json, s, f"wrote {out}: {s['grasps']} grasps x {s['views']} views, {s['width']}x{s['height']} "
                      f"({s['bytes'] // 1024} KB); {verdicts} ({s['seconds']:.1f} s)")


# ----------------------------------------------------------------------------------- train, predict
LEARNER_SECTIONS = ("train", "samples", "model", "loss")


def _learner_sections() -> dict:
    from .training.losses import LossWeights
    from .training.model import PredictorConfig
    from .training.samples import SampleConfig
    from .training.settings import TrainConfig

    return {"train": TrainConfig, "samples": SampleConfig, "model": PredictorConfig, "loss": LossWeights}



@main.command("train")
@click.option("--run", "--run-dir", "run_dir", required=True,
              help="Run directory whose verified grasps and objects train the predictor (--run-dir under torchrun, whose own "
                   "options take --run).")
@click.option("--hand", required=True, help="Hand whose grasps to predict (a built-in name).")
@click.option("--category", "categories", multiple=True, help="Train on these categories only (repeatable; default: all).")
@click.option("--out", required=True, help="Training folder: last.pt (resume), best.pt, log.csv, loss.png, train.json.")
@_settings_options("training.settings", "TrainConfig")
@click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Settings of train, samples, model and loss, e.g. --set model.dim=128 --set samples.source=render.")
@device_option
@restart_option
@json_option
def train_cmd(run_dir, hand, categories, out, sets, device, restart, as_json, **opts):
    """Train the grasp predictor on a run's verified grasps (resumes in --out after a kill)."""
    from .config import build, parse_sets, values_of
    from .training.train import train

    parsed = parse_sets(sets)
    secs = _learner_sections()
    other = sorted(set(parsed) - set(secs))
    if other:
        raise CordexError(f"--set {other[0]}.…", f"this command takes settings of {', '.join(LEARNER_SECTIONS)}")
    values, labels = values_of(opts, secs["train"])
    cfg = build(secs["train"], values, parsed.get("train"), labels)
    sample_cfg = build(secs["samples"], None, parsed.get("samples"))
    loss_cfg = build(secs["loss"], None, parsed.get("loss"))
    if os.path.isfile(out):
        raise CordexError(f"--out {out}", "is a file; a training writes a folder")
    with _quiet_stdout():
        s = train(run_dir, hand, out, cfg, sample_cfg, parsed.get("model"), loss_cfg, list(categories), device=device,
                  restart=restart, progress=None if as_json else _tqdm_steps)
    if int(os.environ.get("RANK", 0)) != 0:
        return  # under torchrun, rank 0 speaks for all
    val = s["val"]
    lines = [f"trained {s['hand']} predictor to step {s['step']}/{s['steps']} ({s['steps_this_run']} this run) in {out}: "
             f"loss {s['loss']:.4g}, D error {s['d_err_mm']:.2f} mm; {s['samples_per_s']} samples/s on {s['device']}"
             if s["loss"] is not None else f"{out}: already at step {s['step']}/{s['steps']}",
             f"  {s['train_objects']} training objects, {s['val_objects']} validation objects, {s['parameters']:,} parameters"]
    if val:
        lines.append(f"  validation: loss {val['total']:.4g}, D error {val['d_err_mm']:.2f} mm")
    _emit(as_json, s, "\n".join(lines))


def _tqdm_steps(**kw):
    from tqdm import tqdm

    return tqdm(file=sys.stderr, dynamic_ncols=True, **kw)


@main.command("predict")
@click.option("--checkpoint", required=True, help="A training's best.pt (or last.pt).")
@click.option("--observation", default=None, help="Observation file (.npz: depth, rgb, mask, intrinsics; see `cordex predict --help`).")
@click.option("--object", "object_path", default=None, help="Object USD: render the observation of it (with --pose, --camera), "
              "or the object an --observation shows (then the file needs cam_pose and object_pose).")
@click.option("--pose", default="0,0,0,1,0,0,0", show_default=True, help="World pose of the rendered object: x,y,z[,qw,qx,qy,qz].")
@click.option("--camera", default=None, help="Camera position x,y,z looking at the object (default: 0.5 m away along (1,-1,1)).")
@click.option("--width", default=256, show_default=True, type=click.IntRange(16, 4096), help="Rendered image width, pixels.")
@click.option("--height", default=256, show_default=True, type=click.IntRange(16, 4096), help="Rendered image height, pixels.")
@click.option("--noise", default="stereo", show_default=True, type=click.Choice(["none", "stereo", "tof"]), help="Depth noise of the rendered view.")
@click.option("--save-observation", default=None, help="Also write the rendered observation here (.npz).")
@click.option("--num", default=8, show_default=True, type=click.IntRange(1, 100000), help="Grasps to predict (one CVAE sample each).")
@click.option("--out", required=True, help="Grasp set (.npz): on the object when it is known, else in the camera frame.")
@click.option("--hand", default=None, help="Refuse a checkpoint of another hand.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0), help="Seed of the point picks and latent samples.")
@click.option("--refine", default=0, show_default=True, type=click.IntRange(0, 100000),
              help="Refine each grasp with this many iterations of the Adapt energy (needs the object; 0: none).")
@device_option
@json_option
def predict_cmd(checkpoint, observation, object_path, pose, camera, width, height, noise, save_observation, num, out, hand, seed,
                refine, device, as_json):
    """Predict K grasps from one RGB-D observation (a file, or rendered from --object) and recover them."""
    from .training.predict import Predictor, parse_pose, read_observation, render_observation, write_observation, write_predicted_grasps

    if observation is None and object_path is None:
        raise CordexError("predict", "give --observation OBS.npz, or --object OBJ to render one")
    check_output(out, "file", (".npz",), inputs=tuple(p for p in (checkpoint, observation, object_path) if p))
    if save_observation:
        if os.path.realpath(save_observation) == os.path.realpath(out):
            raise CordexError(f"--save-observation {save_observation}", f"is also --out {out}; write the observation and "
                                                                        f"the grasps to different files")
        check_output(save_observation, "file", (".npz",), inputs=(out,))
    predictor = Predictor(checkpoint, device=device, hand=hand)
    if observation is not None:
        obs = read_observation(observation)
    else:
        cam = parse_pose(camera, "--camera")[:3] if camera else None
        obs = render_observation(object_path, parse_pose(pose), cam, width, height, 45.0, noise, seed, device)
        if save_observation:
            write_observation(save_observation, obs)
    res = predictor(obs, num, seed)
    from .training.refine import RefineConfig

    t0 = time.perf_counter()
    gs, frame = write_predicted_grasps(out, predictor, res, obs, object_path, RefineConfig(iterations=refine) if refine else None, device)
    t_write = time.perf_counter() - t0
    s = {"out": out, "grasps": len(gs), "hand": predictor.hand.name, "frame": frame, "checkpoint_step": predictor.step,
         "residual_mm": float(np.median(res["residual_mm"])), "fit_mm": float(np.median(res["fit_mm"])),
         "seconds": round(res["seconds"], 4), "seconds_model": round(res["seconds_model"], 4),
         "seconds_recovery": round(res["seconds_recovery"], 4), "device": str(predictor.device), "refine": refine,
         "seconds_refine_and_write": round(t_write, 4)}
    where = f"on {os.path.basename(gs.meta['objects'][0]['path'])}" if frame == "object" else "in the camera frame (no object)"
    _emit(as_json, s, f"predicted {s['grasps']} {s['hand']} grasps {where} into {out} in {s['seconds']:.3f} s on {s['device']} "
                      f"(model {s['seconds_model']:.3f} s, recovery {s['seconds_recovery']:.3f} s); median IK residual "
                      f"{s['residual_mm']:.2f} mm")



@main.command("eval")
@click.option("--run", "run_dir", required=True, help="Run directory whose held-out objects are evaluated.")
@click.option("--hand", required=True, help="Hand (built-in name); every checkpoint must be of it.")
@click.option("--checkpoint", "checkpoints", multiple=True, help="A trained predictor (repeatable: the full model, ablations, the D(R,O) baseline).")
@click.option("--no-engine", is_flag=True, help="Leave out the data engine's row (the run's own adapted grasps).")
@click.option("--out", required=True, help="Folder: table.md, table.csv, chart.png, eval.json, grasps_*.npz, verify_*.npz.")
@_settings_options("training.evaluate", "EvalConfig")
@click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Settings of eval and verify (verify: of the predicted grasps and of --engine-ablations; without it, the "
                   "defaults and the run's own verify settings).")
@device_option
@json_option
def eval_cmd(run_dir, hand, checkpoints, no_engine, out, sets, device, as_json, **opts):
    """Table I on a run's test split: success per category of each predictor and of the data engine."""
    from .config import build, parse_sets, values_of
    from .training.evaluate import EvalConfig, evaluate
    from .verify import VerifyConfig

    parsed = parse_sets(sets)
    other = sorted(set(parsed) - {"eval", "verify"})
    if other:
        raise CordexError(f"--set {other[0]}.…", "this command takes settings of eval and verify")
    values, labels = values_of(opts, EvalConfig)
    cfg = build(EvalConfig, values, parsed.get("eval"), labels)
    # no verify settings given: the defaults for the predicted grasps, the run's own for the engine's ablation rows
    vcfg = build(VerifyConfig, None, parsed.get("verify")) if parsed.get("verify") else None
    with _quiet_stdout():
        s = evaluate(run_dir, hand, list(checkpoints), out, cfg, device=device, progress=_progress(as_json), verify_cfg=vcfg,
                     engine=not no_engine)
    lines = [f"{hand} on the {s['split']} split of {run_dir} ({len(s['objects'])} objects): success (all categories)"]
    for label, per in s["rows"].items():
        a = per["all"]
        lines.append(f"  {label:22s} {a['success']}/{a['n']} ({100 * a['success'] / max(a['n'], 1):.1f} %)")
    lines.append(f"  tables in {out}/table.md, table.csv, chart.png")
    _emit(as_json, s, "\n".join(lines))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
