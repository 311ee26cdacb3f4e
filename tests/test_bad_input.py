"""Bad input through the CLI: every case exits 2 with one ``error:`` line naming the input, and no new files.

The README promises: bad input exits with status 2 and prints exactly one line on stderr, starting
with ``error:``, that names the offending input (the option, the file, the prim, the grasp
index...), never a Python traceback, and leaves no new files behind (no partial outputs, no
temporary ``.*.tmp*`` files, no empty folders). This module holds that promise to a corpus of bad
input, one case per line of ``CASES``; a new command or option joins the corpus when it is added.

Each case is ``(argv, needle)``: it runs ``cordex *argv`` as a process of its own in a fresh, empty
working folder (outputs are relative paths into it), and the error line must contain ``needle``.
(Processes are forked from a server that imported the CLI once, see ``cordex_runner``;
``CORDEX_BAD_INPUT_SUBPROCESS=1`` starts a fresh ``python -m cordex_warp.cli`` per case instead,
with the same verdicts, about 3x slower.) Nothing under the working folder or the inputs folder may
appear, disappear or change (``.lock`` files count by existence, manifests without clock fields).
Inputs are built once per module (``inputs``) and referred to as ``{name}`` in argv and needle.
Stale-state cases (a re-run with other settings, a manifest that does not parse, a file changed
behind a job's back, a folder locked by another process) first copy state into the working folder
with ``setup``; the files there after the setup are the ones that must still be there, unchanged.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import zipfile

import numpy as np
import pytest

CASE_TIMEOUT_S = 60  # a case that is not refused may start real work: stop it, it fails anyway


# ----------------------------------------------------------------------------------- helpers
def _cli(argv, cwd, timeout=300, check=True):
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    r = subprocess.run([sys.executable, "-m", "cordex_warp.cli", *map(str, argv)], cwd=cwd, capture_output=True,
                       text=True, env=env, timeout=timeout)
    if check:
        assert r.returncode == 0, f"building inputs: cordex {' '.join(map(str, argv))} failed:\n{r.stderr[-3000:]}"
    return r


_CLOCK_KEYS = {"started", "finished", "seconds"}


def _manifest_digest(data: bytes) -> str:
    """A job manifest's (run.json, job.json) content without its clock fields: a run that refuses at
    stage N may record stages before N as finished again (same shards, a new time)."""
    import hashlib

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in _CLOCK_KEYS}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    try:
        return "json:" + hashlib.sha256(json.dumps(strip(json.loads(data)), sort_keys=True).encode()).hexdigest()
    except ValueError:
        return hashlib.sha256(data).hexdigest()


def _snapshot(root) -> dict:
    """{relative path: (kind, SHA-256)} of everything under ``root`` (folders included, so that an
    empty folder left behind shows). A ``.lock`` file only counts by its existence: a job that
    refuses may write its pid there; manifests are compared without their clock fields."""
    import hashlib

    out = {}
    for d, dirs, files in os.walk(root):
        for n in dirs:
            out[os.path.relpath(os.path.join(d, n), root)] = ("dir",)
        for n in files:
            p = os.path.join(d, n)
            if n == ".lock" or not os.path.isfile(p):
                out[os.path.relpath(p, root)] = ("file",)
            else:
                with open(p, "rb") as fh:
                    data = fh.read()
                digest = _manifest_digest(data) if n in ("run.json", "job.json") else hashlib.sha256(data).hexdigest()
                out[os.path.relpath(p, root)] = ("file", digest)
    return out


def _diff(before: dict, after: dict) -> dict:
    return {"new": sorted(set(after) - set(before)), "gone": sorted(set(before) - set(after)),
            "changed": sorted(k for k in set(before) & set(after) if before[k] != after[k])}


def _save_npz(path, meta, arrays):
    np.savez(path, meta=np.array(json.dumps(meta) if isinstance(meta, dict) else meta), **arrays)


def _grasps(inputs):
    with np.load(inputs["g"], allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in z.files if k != "meta"}
    return meta, arrays


@contextlib.contextmanager
def _flock(path):
    """Hold ``path`` locked as another cordex process would (``fcntl.flock``)."""
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.ftruncate(fd, 0)
        os.write(fd, b"999999")
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


# ----------------------------------------------------------------------------------- inputs
@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict:
    """Small valid inputs built once with the CLI, and bad ones crafted from them: {name: absolute path}."""
    d = tmp_path_factory.mktemp("bad_input_inputs")
    p = {"IN": str(d)}

    def f(name):
        p[name.replace(".", "_").replace("/", "_")] = str(d / name)
        return str(d / name)

    # valid inputs ------------------------------------------------------------------------------
    _cli(["objects", "generate", "--category", "drill", "--count", 2, "--out", "objs"], d)
    p["objs"] = str(d / "objs")
    p["obj"], p["obj2"] = str(d / "objs" / "drill_s0_0000.usda"), str(d / "objs" / "drill_s0_0001.usda")
    _cli(["contacts", "from-regions", p["obj"], "--out", "c.json"], d)
    p["c"] = f("c.json")
    _cli(["adapt", "--hand", "inspire", "--object", p["obj"], "--contacts", p["c"], "--num", 2, "--iterations", 2,
          "--samples", 64, "--device", "cpu", "--out", "g.npz"], d)
    p["g"] = f("g.npz")
    _cli(["verify", "g.npz", "--out", "r.npz", "--close-steps", 2, "--push-steps", 2, "--record", 0, "--device", "cpu"], d)
    p["r"] = f("r.npz")
    p["rec"] = str(d / "r.recordings" / "grasp_00000.npz")
    _cli(["export-usd", "--hand", "inspire", "--object", p["obj"], "--grasps", "g.npz", "--clamp", "--out", "s.usda"], d)
    p["scene"], p["hand_usd"] = f("s.usda"), str(d / "inspire.usda")
    _cli(["hands", "export", "shadow", "--format", "urdf", "--out", "shadow.urdf"], d)
    p["urdf"] = f("shadow.urdf")
    _cli(["render", "--object", "objs", "--views", 1, "--width", 16, "--height", 16, "--points", 16, "--device", "cpu",
          "--out", "ren"], d)
    p["ren"] = str(d / "ren")
    _cli(["run", "--out", "myrun", "--count", 1, "--category", "drill", "--hand", "inspire", "--no-adapt", "--no-render",
          "--no-newton", "--no-verify"], d)
    p["run"] = str(d / "myrun")
    p["demo"] = str(d / "myrun" / "demos" / "drill")  # a built-in demo, ingested by the run
    shutil.copytree(p["demo"], d / "demo_trunc")
    with open(d / "demo_trunc" / "frames.npz", "r+b") as fh:
        fh.truncate(1000)
    p["demo_trunc"] = str(d / "demo_trunc")
    os.makedirs(d / "demo_empty")
    p["demo_empty"] = str(d / "demo_empty")

    # a mesh to import (metres), the generated drill's surface
    import trimesh

    from cordex_warp.scenes.object_usd import read_object_usd

    a = read_object_usd(p["obj"])
    trimesh.Trimesh(a.vertices, a.faces, process=False).export(f("drill.stl"))
    p["nf"] = str(len(a.faces))

    # bad grasp sets --------------------------------------------------------------------------------
    meta, arrays = _grasps(p)
    open(f("empty.npz"), "wb").close()
    with open(f("text.npz"), "w") as fh:
        fh.write("this is not a zip file\n")
    raw = open(p["g"], "rb").read()
    with open(f("trunc.npz"), "wb") as fh:
        fh.write(raw[: len(raw) // 2])
    np.savez(f("nometa.npz"), **arrays)
    _save_npz(f("meta_notjson.npz"), "{not json", arrays)
    _save_npz(f("meta_format.npz"), dict(meta, format="cordex-verify"), arrays)
    _save_npz(f("meta_v99.npz"), dict(meta, version=99), arrays)
    _save_npz(f("missing_q.npz"), meta, {k: v for k, v in arrays.items() if k != "q"})
    _save_npz(f("rows.npz"), meta, dict(arrays, energy=arrays["energy"][:1]))
    a2 = dict(arrays, root_pos=arrays["root_pos"].copy())
    a2["root_pos"][1, 0] = np.nan
    _save_npz(f("nan_root.npz"), meta, a2)
    _save_npz(f("joints7.npz"), meta, dict(arrays, q=np.zeros((2, 7))))  # 7 columns, hand has 6
    m7 = dict(meta, actuated=meta["actuated"] + ["extra_joint"])
    _save_npz(f("joints7_meta.npz"), m7, dict(arrays, q=np.zeros((2, 7))))  # consistent file, wrong for inspire
    a2 = dict(arrays, root_quat=arrays["root_quat"].copy())
    a2["root_quat"][0] = 0.0
    _save_npz(f("zero_quat.npz"), meta, a2)
    _save_npz(f("far_q.npz"), meta, dict(arrays, q=arrays["q"] + 100.0))
    _save_npz(f("dtype_str.npz"), meta, dict(arrays, root_pos=arrays["root_pos"].astype(str)))
    _save_npz(f("dtype_int.npz"), meta, dict(arrays, q=arrays["q"].astype(np.int64)))
    _save_npz(f("dtype_oi.npz"), meta, dict(arrays, object_index=arrays["object_index"].astype(np.float64)))
    _save_npz(f("oi_range.npz"), meta, dict(arrays, object_index=np.full_like(arrays["object_index"], 5)))
    _save_npz(f("g_zero.npz"), meta, {k: v[:0] for k, v in arrays.items()})  # a grasp set of no grasps
    mo = dict(meta, objects=[dict(o, path="nowhere/drill_s0_0000.usda") for o in meta["objects"]])
    _save_npz(f("obj_missing.npz"), mo, arrays)
    _save_npz(f("g_other.npz"), meta, dict(arrays, root_pos=arrays["root_pos"] + 0.001))  # valid, but not the verified set
    _save_npz(f("shape_quat.npz"), meta, dict(arrays, root_quat=arrays["root_quat"][:, :3]))
    with zipfile.ZipFile(f("pickled.npz"), "w") as zf:  # an object array: np.load refuses it without allow_pickle
        import io

        buf = io.BytesIO()
        np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        zf.writestr("meta.npy", buf.getvalue())

    # bad verification results / recordings
    with np.load(p["r"], allow_pickle=False) as z:
        rmeta, rarr = str(z["meta"]), {k: z[k] for k in z.files if k != "meta"}
    np.savez(f("r_short.npz"), meta=np.array(rmeta), **{k: v[:1] for k, v in rarr.items()})
    with np.load(p["rec"], allow_pickle=False) as z:
        rec = {k: z[k] for k in z.files}
    np.savez(f("r.recordings/rec_bad.npz"), **dict(rec, link_pose=rec["link_pose"][:, :3, :4]))  # beside its object path
    shutil.copy(p["g"], f("g_copy.npz"))

    # bad USD -----------------------------------------------------------------------------------------
    txt = open(p["obj"]).read()
    with open(f("trunc.usda"), "w") as fh:
        fh.write(txt[: len(txt) // 2])
    open(f("empty.usda"), "w").close()
    with open(f("text.usda"), "w") as fh:
        fh.write("hello, I am not USD\n")
    os.makedirs(d / "lone")
    shutil.copy(p["scene"], d / "lone" / "s.usda")  # a scene without the assets it references
    p["lone_scene"] = str(d / "lone" / "s.usda")
    for name, old_, new_ in [("obj_badfinger.usda", 'cordex:designatedFingers = ["index"]', 'cordex:designatedFingers = ["pinky"]'),
                             ("obj_nofinger.usda", 'cordex:designatedFingers = ["index"]', "cordex:designatedFingers = []"),
                             ("obj_evilname.usda", 'cordex:name = "drill_s0_0000"', 'cordex:name = "../../evil"'),
                             ("obj_dotname.usda", 'cordex:name = "drill_s0_0000"', 'cordex:name = ".hidden"'),
                             ("obj_idx_extra.usda", "int[] faceVertexIndices = [", "int[] faceVertexIndices = [0, "),
                             ("obj_idx_extra3.usda", "int[] faceVertexIndices = [", "int[] faceVertexIndices = [0, 1, 2, "),
                             ("obj_part_short.usda", "primvars:cordex:partId = [0, ", "primvars:cordex:partId = ["),
                             ("obj_part_long.usda", "primvars:cordex:partId = [", "primvars:cordex:partId = [0, "),
                             ("obj_part_range.usda", "primvars:cordex:partId = [0, ", "primvars:cordex:partId = [6, ")]:
        write_edit(f(name), txt, old_, new_)

    htxt = open(p["hand_usd"]).read()
    i = htxt.index("cordex:contact:normal = [(")
    first_normal = htxt[i: htxt.index("), ", i) + 3]  # the attribute up to its second point
    for name, old_, new_ in [("h_pos_extra.usda", "cordex:contact:position = [(", "cordex:contact:position = [(0, 0, 0), ("),
                             ("h_normal_short.usda", first_normal, "cordex:contact:normal = ["),
                             ("h_radius_short.usda", "cordex:fingertip:radius = [0, 0, 0, 0, 0]", "cordex:fingertip:radius = [0]"),
                             ("h_finger_extra.usda", "cordex:contact:finger = [", "cordex:contact:finger = [1, "),
                             ("h_finger_index.usda", "cordex:contact:finger = [1,", "cordex:contact:finger = [9,"),
                             ("h_segment_index.usda", "cordex:contact:segment = [0,", "cordex:contact:segment = [5,"),
                             ("h_fingers_unknown.usda", 'cordex:fingers = ["thumb"', 'cordex:fingers = ["pinky"'),
                             ("h_fingers_twice.usda", 'cordex:fingers = ["thumb", "index"', 'cordex:fingers = ["thumb", "thumb"')]:
        write_edit(f(name), htxt, old_, new_)

    # bad contacts ------------------------------------------------------------------------------------
    cj = json.load(open(p["c"]))

    def cjson(name, d_):
        with open(f(name), "w") as fh:
            json.dump(d_, fh)

    fing = next(iter(cj["fingers"]))
    cjson("c_finger.json", dict(cj, fingers={"claw": cj["fingers"][fing]}))
    with open(f("c_nan.json"), "w") as fh:
        fh.write(json.dumps(cj).replace(str(cj["fingers"][fing][0]["position"][0]), "NaN", 1))
    bad = json.loads(json.dumps(cj))
    bad["fingers"][fing][0]["normal"] = [0.0, 0.0, 5.0]
    cjson("c_normal.json", bad)
    bad = json.loads(json.dumps(cj))
    bad["fingers"][fing][0]["confidence"] = -1.0
    cjson("c_conf.json", bad)
    bad = json.loads(json.dumps(cj))
    bad["fingers"][fing][0]["position"] = [1.0, 2.0]
    cjson("c_pos2.json", bad)
    bad = json.loads(json.dumps(cj))
    bad["fingers"][fing][0]["position"] = [5.0, 5.0, 5.0]  # 5 m off the object
    cjson("c_far.json", bad)
    cjson("c_nofingers.json", dict(cj, fingers={}))
    cjson("c_format.json", dict(cj, format="cordex-run"))
    cjson("c_v99.json", dict(cj, version=99))
    cjson("c_other.json", dict(cj, object_name="hammer_s0_0000"))
    cjson("c_camera.json", dict(cj, frame="camera"))
    cjson("c_list.json", [1, 2, 3])
    with open(f("c_notjson.json"), "w") as fh:
        fh.write("{\"format\": \"cordex-contacts\", ")

    # bad meshes and region files --------------------------------------------------------------------
    with open(f("notmesh.stl"), "w") as fh:
        fh.write("this is not a mesh\n")
    open(f("empty.obj"), "w").close()
    with open(f("nan.obj"), "w") as fh:
        fh.write("v 0 0 0\nv 0.1 0 0\nv 0 nan 0\nv 0 0 0.1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n")
    with open(f("faces_commas.txt"), "w") as fh:
        fh.write("0,1,2,3\n")
    with open(f("faces_words.txt"), "w") as fh:
        fh.write("zero one two\n")
    with open(f("faces_float.txt"), "w") as fh:
        fh.write("0.5 1.5\n")
    with open(f("faces_oob.txt"), "w") as fh:
        fh.write("0 1 99999999\n")
    np.save(f("faces_float.npy"), np.array([0.5, 1.5]))
    with open(f("faces_neg.txt"), "w") as fh:
        fh.write("-1 -2\n")

    # bad hand files
    shutil.copy(p["urdf"], f("bare.urdf"))  # no annotation file beside it
    with open(f("broken.urdf"), "w") as fh:
        fh.write("<robot name='x'><link name='a'>")
    with open(f("ann_bad.json"), "w") as fh:
        json.dump({"format": "cordex-hand-annotations", "version": 1, "fingers": {"claw": {"tip": [0, 0, 0]}}}, fh)
    return p


# ----------------------------------------------------------------------------------- setups (stale state)
def copy(*names):
    """Copy inputs (files or folders) into the working folder under the same base name."""

    def setup(work, inp):
        for n in names:
            src = inp[n]
            dst = os.path.join(work, os.path.basename(src))
            (shutil.copytree if os.path.isdir(src) else shutil.copy2)(src, dst)

    return setup


def mkdir(*names):
    def setup(work, inp):
        for n in names:
            os.makedirs(os.path.join(work, n))

    return setup


def touch(*names):
    def setup(work, inp):
        for n in names:
            with open(os.path.join(work, n), "w") as fh:
                fh.write("x\n")

    return setup


def chain(*setups):
    def setup(work, inp):
        for s in setups:
            s(work, inp)

    return setup


def edit(rel, fn):
    """Rewrite the working folder's file ``rel`` with ``fn(text) -> text``."""

    def setup(work, inp):
        p = os.path.join(work, rel)
        with open(p) as fh:
            t = fh.read()
        with open(p, "w") as fh:
            fh.write(fn(t))

    return setup


def edit_json(rel, fn):
    def setup(work, inp):
        p = os.path.join(work, rel)
        with open(p) as fh:
            d = json.load(fh)
        fn(d)
        with open(p, "w") as fh:
            json.dump(d, fh)

    return setup


def _v99(d):
    d["version"] = 99


def _stages_list(d):
    d["stages"] = []


def _stage_field(stage, key, value):
    """An edit_json function setting ``stages.<stage>.<key>`` of a manifest to ``value``."""

    def fn(d):
        d["stages"][stage][key] = value

    return fn


def _shard_field(stage, key, value):
    """An edit_json function setting ``key`` of the first shard record of ``stages.<stage>`` to ``value``."""

    def fn(d):
        next(iter(d["stages"][stage]["shards"].values()))[key] = value

    return fn


def stale_parts(rel, fmt, stage, corrupt=False):
    """A ``<out>.parts/job.json`` left by an interrupted run of ``stage`` with other settings (or one that does not parse)."""

    def setup(work, inp):
        os.makedirs(os.path.join(work, rel))
        data = {"format": fmt, "version": 1, "stages": {stage: {
            "status": "running", "settings": {stage: {"iterations": 3, "close_steps": 3}}, "settings_hash": "0" * 64,
            "shards_total": 1, "shards": {}}}}
        with open(os.path.join(work, rel, "job.json"), "w") as fh:
            fh.write("{\"format\": " if corrupt else json.dumps(data))
        with open(os.path.join(work, rel, ".lock"), "w") as fh:
            fh.write("12345")

    return setup


def remove(rel):
    def setup(work, inp):
        os.remove(os.path.join(work, rel))

    return setup


def write_edit(path: str, text: str, old: str, new: str):
    """``text`` with its first ``old`` replaced by ``new``, written to ``path`` (a file broken in one place)."""
    assert old in text, old
    with open(path, "w") as fh:
        fh.write(text.replace(old, new, 1))


# ----------------------------------------------------------------------------------- the corpus
def case(id_, argv, needle, setup=None, lock=None):
    return pytest.param(argv, needle, setup, lock, id=id_)


OBJ_ARGS = ["--object", "{obj}", "--contacts", "{c}"]
FAST_ADAPT = ["--num", "2", "--iterations", "2", "--samples", "64", "--device", "cpu"]
ADAPT = ["adapt", "--hand", "inspire", *OBJ_ARGS, *FAST_ADAPT]
FAST_VERIFY = ["--close-steps", "2", "--push-steps", "2", "--device", "cpu"]
RENDER = ["render", "--object", "{obj}", "--views", "1", "--width", "16", "--height", "16", "--points", "16", "--device", "cpu"]
CHEAP_RUN = ["--count", "1", "--category", "drill", "--hand", "inspire", "--no-adapt", "--no-render", "--no-newton", "--no-verify"]
EXPORT = ["export-usd", "--hand", "inspire", "--object", "{obj}"]
IMPORT = ["objects", "import", "{drill_stl}", "--category", "drill", "--collision", "hull"]
FUNC = "--functional"
GOOD_REGION = "trigger=plane:0,0,1,0"

DEMO_MAKE = ["demo", "make", "--category", "drill", "--frames", "2", "--size", "32", "--device", "cpu"]
SNAPSHOT = ["snapshot", "--views", "1", "--width", "32", "--height", "32", "--device", "cpu"]
TRANSFER = ["transfer", "--demo", "{demo}", "--object", "{obj}", "--device", "cpu", "--views", "8", "--size", "32"]

CASES = [
    # --- demo make / ingest, transfer --------------------------------------------------------------------
    case("demo-make-category-unknown", ["demo", "make", "--category", "toaster", "--out", "d"], "toaster"),
    case("demo-make-frames-one", [*DEMO_MAKE, "--frames", "1", "--out", "d"], "--frames"),
    case("demo-make-frames-huge", [*DEMO_MAKE, "--frames", "100000", "--out", "d"], "--frames"),
    case("demo-make-size-tiny", [*DEMO_MAKE, "--size", "4", "--out", "d"], "--size"),
    case("demo-make-noise-negative", [*DEMO_MAKE, "--noise", "-1", "--out", "d"], "--noise"),
    case("demo-make-seed-negative", [*DEMO_MAKE, "--seed", "-1", "--out", "d"], "--seed"),
    case("demo-make-out-is-file", [*DEMO_MAKE, "--out", "{c}"], "{c}"),
    case("demo-make-out-not-empty", [*DEMO_MAKE, "--out", "{objs}"], "{objs}"),
    case("demo-ingest-missing", ["demo", "ingest", "nothing"], "nothing"),
    case("demo-ingest-not-a-demo", ["demo", "ingest", "{demo_empty}"], "demo.json"),
    case("demo-ingest-truncated-frames", ["demo", "ingest", "{demo_trunc}"], "frames.npz"),
    case("demo-ingest-contact-distance-zero", ["demo", "ingest", "{demo}", "--contact-distance", "0"], "--contact-distance"),
    case("transfer-demo-missing", ["transfer", "--demo", "nothing", "--object", "{obj}", "--out", "t"], "nothing"),
    case("transfer-demo-truncated", ["transfer", "--demo", "{demo_trunc}", "--object", "{obj}", "--out", "t"], "frames.npz"),
    case("transfer-object-missing", ["transfer", "--demo", "{demo}", "--object", "missing.usda", "--out", "t"], "missing.usda"),
    case("transfer-object-truncated", [*TRANSFER, "--object", "{trunc_usda}", "--out", "t"], "{trunc_usda}"),
    case("transfer-object-name-traversal", [*TRANSFER, "--object", "{obj_evilname_usda}", "--out", "t"], "{obj_evilname_usda}"),
    case("transfer-views-tiny", [*TRANSFER, "--views", "2", "--out", "t"], "--views"),
    case("transfer-k-zero", [*TRANSFER, "--k", "0", "--out", "t"], "--k"),
    case("transfer-eps-zero", [*TRANSFER, "--eps", "0", "--out", "t"], "--eps"),
    case("transfer-matcher-unknown", [*TRANSFER, "--matcher", "magic", "--out", "t"], "--matcher"),
    case("transfer-loftr-without-weights", [*TRANSFER, "--matcher", "loftr", "--out", "t"], "transfer.weights"),
    case("transfer-loftr-weights-missing", [*TRANSFER, "--matcher", "loftr", "--set", "transfer.weights=none.pt", "--out", "t"],
         "none.pt"),
    case("transfer-set-other-section", [*TRANSFER, "--set", "adapt.num=2", "--out", "t"], "adapt"),
    case("transfer-out-is-file", [*TRANSFER, "--out", "{c}"], "{c}"),
    case("transfer-address-without-ray", [*TRANSFER, "--address", "127.0.0.1:6379", "--out", "t"], "--address"),
    # --- click usage errors: one error: line like ours -------------------------------------------------
    case("usage-unknown-command", ["frobnicate"], "frobnicate"),
    case("usage-unknown-subcommand", ["hands", "frobnicate"], "frobnicate"),
    case("usage-unknown-option", ["adapt", "--bogus"], "--bogus"),
    case("usage-missing-required-option", ["hands", "export", "shadow", "--out", "x.usda"], "--format"),
    case("usage-missing-hand", ["adapt", *OBJ_ARGS, "--out", "g.npz"], "--hand"),
    case("usage-missing-out", ["objects", "generate", "--category", "drill"], "--out"),
    case("usage-missing-argument", ["status"], "RUN_DIR"),
    case("usage-extra-argument", ["settings", "adapt", "extra"], "extra"),
    case("usage-not-an-int", ["render", "--object", "{obj}", "--views", "abc", "--out", "d"], "--views"),
    case("usage-bad-choice", ["verify", "{g}", "--out", "r.npz", "--mode", "fast"], "--mode"),
    case("usage-bad-executor", ["objects", "generate", "--category", "drill", "--out", "o", "--executor", "dask"], "--executor"),
    case("usage-option-needs-value", ["adapt", "--hand"], "--hand"),
    # --- settings ------------------------------------------------------------------------------------
    case("settings-unknown-section", ["settings", "nosection"], "nosection"),
    # --- status --------------------------------------------------------------------------------------
    case("status-missing", ["status", "nowhere"], "nowhere"),
    case("status-not-a-run", ["status", "{objs}"], "{objs}"),
    case("status-a-file", ["status", "{g}"], "{g}"),
    case("status-manifest-corrupt", ["status", "myrun"], "run.json", chain(copy("run"), edit("myrun/run.json", lambda t: t[:40]))),
    case("status-manifest-newer", ["status", "myrun"], "run.json", chain(copy("run"), edit_json("myrun/run.json", _v99))),
    case("status-manifest-stages", ["status", "myrun"], "run.json", chain(copy("run"), edit_json("myrun/run.json", _stages_list))),
    case("status-manifest-empty", ["status", "myrun"], "run.json", chain(copy("run"), edit("myrun/run.json", lambda t: ""))),
    *[case(f"status-manifest-{id_}", ["status", "myrun"], needle, chain(copy("run"), edit_json("myrun/run.json", fn)))
      for id_, needle, fn in [
          ("seconds-text", "stages.objects.seconds", _stage_field("objects", "seconds", "slow")),
          ("seconds-negative", "stages.objects.seconds", _stage_field("objects", "seconds", -1.0)),
          ("shards-text", "stages.objects.shards", _stage_field("objects", "shards", "oops")),
          ("shards-not-records", "stages.objects.shards.", _stage_field("objects", "shards", {"k": 3})),
          ("shard-outputs-list", ".outputs", _shard_field("objects", "outputs", ["a"])),
          ("shard-seconds-text", ".seconds", _shard_field("objects", "seconds", "slow")),
          ("status-unknown", "stages.objects.status", _stage_field("objects", "status", "banana")),
          ("shards-total-text", "stages.objects.shards_total", _stage_field("objects", "shards_total", "x")),
          ("items-total-negative", "stages.objects.items_total", _stage_field("objects", "items_total", -5)),
          ("items-total-float", "stages.objects.items_total", _stage_field("objects", "items_total", 1.5)),
          ("settings-hash-number", "stages.objects.settings_hash", _stage_field("objects", "settings_hash", 7)),
          ("settings-list", "stages.objects.settings", _stage_field("objects", "settings", [1]))]],
    # --- hands ---------------------------------------------------------------------------------------
    case("hands-show-unknown", ["hands", "show", "robotiq"], "robotiq"),
    case("hands-show-unknown-json", ["hands", "show", "robotiq", "--json"], "robotiq"),
    case("hands-show-urdf-no-annotations", ["hands", "show", "{bare_urdf}"], "{bare_urdf}"),
    case("hands-show-broken-urdf", ["hands", "show", "{broken_urdf}", "--annotations", "{ann_bad_json}"], "{broken_urdf}"),
    case("hands-show-bad-annotations", ["hands", "show", "{bare_urdf}", "--annotations", "{ann_bad_json}"], "claw"),
    case("hands-show-annotations-missing", ["hands", "show", "{bare_urdf}", "--annotations", "nope.json"], "nope.json"),
    case("hands-show-annotations-not-annotations", ["hands", "show", "{bare_urdf}", "--annotations", "{c}"], "{c}"),
    case("hands-show-json-file", ["hands", "show", "{c}"], "{c}"),
    case("hands-show-object-usd", ["hands", "show", "{obj}"], "{obj}"),
    case("hands-show-truncated-usd", ["hands", "show", "{trunc_usda}"], "{trunc_usda}"),
    *[case(f"hands-show-usd-{id_}", ["hands", "show", f"{{{name}}}"], f"{{{name}}}:/inspire: annotation 'cordex:{attr}'")
      for id_, name, attr in [("position-extra", "h_pos_extra_usda", "contact:position"),
                              ("normal-short", "h_normal_short_usda", "contact:normal"),
                              ("radius-short", "h_radius_short_usda", "fingertip:radius"),
                              ("finger-extra", "h_finger_extra_usda", "contact:finger"),
                              ("finger-index", "h_finger_index_usda", "contact:finger"),
                              ("segment-index", "h_segment_index_usda", "contact:segment"),
                              ("fingers-unknown", "h_fingers_unknown_usda", "fingers"),
                              ("fingers-twice", "h_fingers_twice_usda", "fingers")]],
    case("hands-export-unknown", ["hands", "export", "robotiq", "--format", "usd", "--out", "x.usda"], "robotiq"),
    case("hands-export-wrong-ext", ["hands", "export", "shadow", "--format", "usd", "--out", "x.txt"], "x.txt"),
    case("hands-export-ext-other-format", ["hands", "export", "shadow", "--format", "urdf", "--out", "x.usda"], "x.usda"),
    case("hands-export-mjcf-as-urdf", ["hands", "export", "shadow", "--format", "mjcf", "--out", "x.urdf"], "x.urdf"),
    case("hands-export-out-is-folder", ["hands", "export", "shadow", "--format", "usd", "--out", "x.usda"], "x.usda",
         mkdir("x.usda")),
    case("hands-export-parent-is-file", ["hands", "export", "shadow", "--format", "usd", "--out", "f/x.usda"], "f/x.usda",
         touch("f")),
    # --- objects generate ------------------------------------------------------------------------------
    case("generate-unknown-category", ["objects", "generate", "--category", "toaster", "--out", "o"], "toaster"),
    case("generate-count-negative", ["objects", "generate", "--category", "drill", "--count", "-1", "--out", "o"], "--count"),
    case("generate-count-huge", ["objects", "generate", "--category", "drill", "--count", "100000000", "--out", "o"], "--count"),
    case("generate-seed-negative", ["objects", "generate", "--category", "drill", "--seed", "-1", "--out", "o"], "--seed"),
    case("generate-start-negative", ["objects", "generate", "--category", "drill", "--start", "-1", "--out", "o"], "--start"),
    case("generate-out-is-file", ["objects", "generate", "--category", "drill", "--count", "1", "--out", "f"], "f", touch("f")),
    case("generate-out-parent-is-file", ["objects", "generate", "--category", "drill", "--count", "1", "--out", "f/o"], "f/o",
         touch("f")),
    case("generate-address-without-ray", ["objects", "generate", "--category", "drill", "--count", "1", "--out", "o",
                                          "--address", "127.0.0.1:1"], "--address"),
    case("generate-ray-unreachable", ["objects", "generate", "--category", "drill", "--count", "1", "--out", "o",
                                      "--executor", "ray", "--address", "127.0.0.1:1"], "127.0.0.1:1"),
    case("generate-ray-bad-address", ["objects", "generate", "--category", "drill", "--count", "1", "--out", "o",
                                      "--executor", "ray", "--address", "nohost"], "nohost"),
    case("generate-out-is-render-dataset", ["objects", "generate", "--category", "drill", "--count", "1", "--out", "ren"], "ren",
         copy("ren")),
    case("generate-stale-job-corrupt", ["objects", "generate", "--category", "drill", "--count", "2", "--out", "objs"],
         "job.json", chain(copy("objs"), edit("objs/job.json", lambda t: t[: len(t) // 2]))),
    case("generate-stale-job-newer", ["objects", "generate", "--category", "drill", "--count", "2", "--out", "objs"],
         "job.json", chain(copy("objs"), edit_json("objs/job.json", _v99))),
    case("generate-stale-output-changed", ["objects", "generate", "--category", "drill", "--count", "2", "--out", "objs"],
         "drill_s0_0000.usda", chain(copy("objs"), edit("objs/drill_s0_0000.usda", lambda t: t + "\n# edited\n"))),
    case("generate-stale-locked", ["objects", "generate", "--category", "drill", "--count", "2", "--out", "objs"], "objs",
         copy("objs"), lock="objs/.lock"),
    case("show-missing", ["objects", "show", "missing.usda"], "missing.usda"),
    case("show-truncated", ["objects", "show", "{trunc_usda}"], "{trunc_usda}"),
    case("show-empty", ["objects", "show", "{empty_usda}"], "{empty_usda}"),
    case("show-text", ["objects", "show", "{text_usda}"], "{text_usda}"),
    case("show-hand-usd", ["objects", "show", "{hand_usd}"], "{hand_usd}"),
    case("show-scene-usd", ["objects", "show", "{scene}"], "{scene}"),
    case("show-json", ["objects", "show", "{c}"], "{c}"),
    case("show-npz", ["objects", "show", "{g}"], "{g}"),
    case("show-folder", ["objects", "show", "{objs}"], "{objs}"),
    case("show-designated-finger-unknown", ["objects", "show", "{obj_badfinger_usda}"],
         "{obj_badfinger_usda}:/drill_s0_0000: designated finger 'pinky'"),
    case("show-designated-fingers-empty", ["objects", "show", "{obj_nofinger_usda}"],
         "{obj_nofinger_usda}:/drill_s0_0000: no designated fingers"),
    case("show-name-traversal", ["objects", "show", "{obj_evilname_usda}"], "{obj_evilname_usda}:/drill_s0_0000: object name '../../evil'"),
    case("show-name-leading-dot", ["objects", "show", "{obj_dotname_usda}"], "{obj_dotname_usda}:/drill_s0_0000: object name '.hidden'"),
    case("show-face-indices-not-triangles", ["objects", "show", "{obj_idx_extra_usda}"], "{obj_idx_extra_usda}:/drill_s0_0000/visual"),
    case("show-face-indices-count-mismatch", ["objects", "show", "{obj_idx_extra3_usda}"], "{obj_idx_extra3_usda}:/drill_s0_0000/visual"),
    case("show-part-ids-short", ["objects", "show", "{obj_part_short_usda}"],
         "{obj_part_short_usda}:/drill_s0_0000/visual: primvars:cordex:partId has"),
    case("show-part-ids-long", ["objects", "show", "{obj_part_long_usda}"],
         "{obj_part_long_usda}:/drill_s0_0000/visual: primvars:cordex:partId has"),
    case("show-part-id-out-of-range", ["objects", "show", "{obj_part_range_usda}"],
         "{obj_part_range_usda}:/drill_s0_0000/visual: primvars:cordex:partId holds 6"),
    case("contacts-object-part-ids-short", ["contacts", "from-regions", "{obj_part_short_usda}", "--out", "c.json"],
         "{obj_part_short_usda}:/drill_s0_0000/visual"),
    case("render-object-part-ids-short", ["render", "--object", "{obj_part_short_usda}", *RENDER[3:], "--out", "d"],
         "{obj_part_short_usda}"),
    case("export-object-part-ids-short", [*EXPORT[:-1], "{obj_part_short_usda}", "--grasps", "{g}", "--clamp", "--out", "s.usda"],
         "{obj_part_short_usda}"),
    # --- objects import ---------------------------------------------------------------------------
    case("import-missing", ["objects", "import", "missing.obj", "--category", "drill", FUNC, GOOD_REGION, "--out", "o.usda"],
         "missing.obj"),
    case("import-not-a-mesh", ["objects", "import", "{notmesh_stl}", "--category", "drill", FUNC, GOOD_REGION, "--out", "o.usda"],
         "{notmesh_stl}"),
    case("import-empty-obj", ["objects", "import", "{empty_obj}", "--category", "drill", FUNC, GOOD_REGION, "--out", "o.usda"],
         "{empty_obj}"),
    case("import-nan-vertices", ["objects", "import", "{nan_obj}", "--category", "drill", FUNC, GOOD_REGION, "--out", "o.usda"],
         "{nan_obj}"),
    case("import-unknown-category", ["objects", "import", "{drill_stl}", "--category", "toaster", FUNC, GOOD_REGION,
                                     "--out", "o.usda"], "toaster"),
    case("import-region-unknown-kind", [*IMPORT, FUNC, "trigger=cone:0,0,1,0", "--out", "o.usda"], "cone"),
    case("import-region-no-kind", [*IMPORT, FUNC, "trigger", "--out", "o.usda"], "trigger"),
    case("import-region-too-few-numbers", [*IMPORT, FUNC, "box:0,0,0", "--out", "o.usda"], "box:0,0,0"),
    case("import-region-too-many-numbers", [*IMPORT, FUNC, "sphere:0,0,0,1,2", "--out", "o.usda"], "sphere:0,0,0,1,2"),
    case("import-region-not-numbers", [*IMPORT, FUNC, "plane:a,b,c,d", "--out", "o.usda"], "plane:a,b,c,d"),
    case("import-region-nan", [*IMPORT, FUNC, "plane:nan,0,1,0", "--out", "o.usda"], "plane:nan,0,1,0"),
    case("import-region-selects-nothing", [*IMPORT, FUNC, "sphere:100,100,100,0.001", "--out", "o.usda"], "sphere:100"),
    case("import-region-bad-face-index", [*IMPORT, FUNC, "faces:0,x,2", "--out", "o.usda"], "faces:0,x,2"),
    case("import-region-face-out-of-range", [*IMPORT, FUNC, "faces:0,99999999", "--out", "o.usda"], "faces:0,99999999"),
    case("import-region-face-range-reversed", [*IMPORT, FUNC, "faces:9-3", "--out", "o.usda"], "faces:9-3"),
    case("import-region-faces-file-commas", [*IMPORT, FUNC, "faces:{faces_commas_txt}", "--out", "o.usda"], "{faces_commas_txt}"),
    case("import-region-faces-file-words", [*IMPORT, FUNC, "faces:{faces_words_txt}", "--out", "o.usda"], "{faces_words_txt}"),
    case("import-region-faces-file-floats", [*IMPORT, FUNC, "faces:{faces_float_txt}", "--out", "o.usda"], "{faces_float_txt}"),
    case("import-region-faces-file-out-of-range", [*IMPORT, FUNC, "faces:{faces_oob_txt}", "--out", "o.usda"], "{faces_oob_txt}"),
    case("import-region-faces-file-negative", [*IMPORT, FUNC, "faces:{faces_neg_txt}", "--out", "o.usda"], "{faces_neg_txt}"),
    case("import-region-faces-npy-floats", [*IMPORT, FUNC, "faces:{faces_float_npy}", "--out", "o.usda"], "{faces_float_npy}"),
    case("import-region-unknown-group", [*IMPORT, FUNC, "group:handle", "--out", "o.usda"], "group:handle"),
    case("import-region-duplicate-name", [*IMPORT, FUNC, "a=plane:0,0,1,0", FUNC, "a=plane:0,0,-1,0", "--out", "o.usda"], "a="),
    case("import-region-overlap", [*IMPORT, FUNC, "a=plane:0,0,1,0", "--avoid", "b=plane:0,0,1,-1", "--out", "o.usda"], "b="),
    case("import-unknown-finger", [*IMPORT, FUNC, GOOD_REGION, "--fingers", "index,claw", "--out", "o.usda"], "claw"),
    case("import-name-traversal", [*IMPORT, FUNC, GOOD_REGION, "--name", "../../evil", "--out", "o.usda"], "--name ../../evil"),
    case("import-name-leading-dot", [*IMPORT, FUNC, GOOD_REGION, "--name", ".hidden", "--out", "o.usda"], "--name .hidden"),
    case("import-name-slash", [*IMPORT, FUNC, GOOD_REGION, "--name", "a/b", "--out", "o.usda"], "--name a/b"),
    case("import-name-empty", [*IMPORT, FUNC, GOOD_REGION, "--name", "", "--out", "o.usda"], "--name"),
    case("import-units-furlong", [*IMPORT, FUNC, GOOD_REGION, "--units", "furlong", "--out", "o.usda"], "furlong"),
    case("import-units-wrong-scale", [*IMPORT, FUNC, GOOD_REGION, "--units", "mm", "--out", "o.usda"], "{drill_stl}"),
    case("import-collision-unknown", [*IMPORT[:-2], FUNC, GOOD_REGION, "--collision", "vhacd", "--out", "o.usda"], "--collision"),
    case("import-out-wrong-ext", [*IMPORT, FUNC, GOOD_REGION, "--out", "o.txt"], "o.txt"),
    case("import-out-is-folder", [*IMPORT, FUNC, GOOD_REGION, "--out", "o.usda"], "o.usda", mkdir("o.usda")),
    case("import-out-parent-is-file", [*IMPORT, FUNC, GOOD_REGION, "--out", "f/o.usda"], "f/o.usda", touch("f")),
    case("import-functional-missing", [*IMPORT, "--out", "o.usda"], "--functional"),
    case("import-scale-zero", [*IMPORT, FUNC, GOOD_REGION, "--scale", "0", "--out", "o.usda"], "--scale"),
    case("import-scale-negative", [*IMPORT, FUNC, GOOD_REGION, "--scale", "-2", "--out", "o.usda"], "--scale"),
    case("import-scale-nan", [*IMPORT, FUNC, GOOD_REGION, "--scale", "nan", "--out", "o.usda"], "--scale"),
    case("import-scale-not-a-number", [*IMPORT, FUNC, GOOD_REGION, "--scale", "big", "--out", "o.usda"], "--scale"),
    case("import-scale-too-large-for-category", [*IMPORT, FUNC, GOOD_REGION, "--scale", "100", "--out", "o.usda"], "--no-size-check"),
    # --- contacts from-regions ------------------------------------------------------------------------------
    case("contacts-missing-object", ["contacts", "from-regions", "missing.usda", "--out", "c.json"], "missing.usda"),
    case("contacts-truncated-object", ["contacts", "from-regions", "{trunc_usda}", "--out", "c.json"], "{trunc_usda}"),
    case("contacts-object-is-json", ["contacts", "from-regions", "{c}", "--out", "c.json"], "{c}"),
    case("contacts-object-is-hand", ["contacts", "from-regions", "{hand_usd}", "--out", "c.json"], "{hand_usd}"),
    case("contacts-object-designated-finger-unknown", ["contacts", "from-regions", "{obj_badfinger_usda}", "--out", "c.json"],
         "{obj_badfinger_usda}"),
    case("contacts-k-zero", ["contacts", "from-regions", "{obj}", "--k", "0", "--out", "c.json"], "--k"),
    case("contacts-k-huge", ["contacts", "from-regions", "{obj}", "--k", "100000", "--out", "c.json"], "--k"),
    case("contacts-seed-negative", ["contacts", "from-regions", "{obj}", "--seed", "-1", "--out", "c.json"], "--seed"),
    case("contacts-set-samples-zero", ["contacts", "from-regions", "{obj}", "--set", "contacts.samples=0", "--out", "c.json"],
         "contacts.samples"),
    case("contacts-set-spacing-zero", ["contacts", "from-regions", "{obj}", "--set", "contacts.spacing=0", "--out", "c.json"],
         "contacts.spacing"),
    case("contacts-set-source-unknown", ["contacts", "from-regions", "{obj}", "--set", "contacts.source=human", "--out", "c.json"],
         "contacts.source"),
    case("contacts-set-other-section", ["contacts", "from-regions", "{obj}", "--set", "adapt.num=1", "--out", "c.json"], "adapt"),
    case("contacts-set-not-a-number", ["contacts", "from-regions", "{obj}", "--set", "contacts.k=abc", "--out", "c.json"],
         "contacts.k"),
    case("contacts-out-wrong-ext", ["contacts", "from-regions", "{obj}", "--out", "c.txt"], "c.txt"),
    case("contacts-out-is-folder", ["contacts", "from-regions", "{obj}", "--out", "c.json"], "c.json", mkdir("c.json")),
    case("contacts-out-parent-is-file", ["contacts", "from-regions", "{obj}", "--out", "f/c.json"], "f/c.json", touch("f")),
    # --- adapt ------------------------------------------------------------------------------------------------
    case("adapt-unknown-hand", ["adapt", "--hand", "robotiq", *OBJ_ARGS, *FAST_ADAPT, "--out", "g.npz"], "robotiq"),
    case("adapt-hand-is-object", ["adapt", "--hand", "{obj}", *OBJ_ARGS, *FAST_ADAPT, "--out", "g.npz"], "{obj}"),
    case("adapt-hand-urdf-no-annotations", ["adapt", "--hand", "{bare_urdf}", *OBJ_ARGS, *FAST_ADAPT, "--out", "g.npz"],
         "{bare_urdf}"),
    case("adapt-object-missing", ["adapt", "--hand", "inspire", "--object", "missing.usda", "--contacts", "{c}", *FAST_ADAPT,
                                  "--out", "g.npz"], "missing.usda"),
    case("adapt-object-truncated", ["adapt", "--hand", "inspire", "--object", "{trunc_usda}", "--contacts", "{c}", *FAST_ADAPT,
                                    "--out", "g.npz"], "{trunc_usda}"),
    case("adapt-object-is-json", ["adapt", "--hand", "inspire", "--object", "{c}", "--contacts", "{c}", *FAST_ADAPT,
                                  "--out", "g.npz"], "{c}"),
    case("adapt-object-designated-fingers-empty", ["adapt", "--hand", "inspire", "--object", "{obj_nofinger_usda}", "--contacts",
                                                   "{c}", *FAST_ADAPT, "--out", "g.npz"], "{obj_nofinger_usda}"),
    case("adapt-object-of-other-contacts", ["adapt", "--hand", "inspire", "--object", "{obj2}", "--contacts", "{c}", *FAST_ADAPT,
                                            "--out", "g.npz"], "{c}"),
    case("adapt-contacts-missing", ["adapt", "--hand", "inspire", "--object", "{obj}", "--contacts", "missing.json", *FAST_ADAPT,
                                    "--out", "g.npz"], "missing.json"),
    *[case(f"adapt-contacts-{n}", ["adapt", "--hand", "inspire", "--object", "{obj}", "--contacts", "{%s}" % key, *FAST_ADAPT,
                                   "--out", "g.npz"], "{%s}" % key)
      for n, key in [("unknown-finger", "c_finger_json"), ("nan", "c_nan_json"), ("non-unit-normal", "c_normal_json"),
                     ("negative-confidence", "c_conf_json"), ("position-of-2", "c_pos2_json"), ("no-fingers", "c_nofingers_json"),
                     ("wrong-format", "c_format_json"), ("newer-version", "c_v99_json"), ("other-object", "c_other_json"),
                     ("a-list", "c_list_json"), ("not-json", "c_notjson_json"), ("off-the-surface", "c_far_json"),
                     ("camera-frame", "c_camera_json"), ("is-npz", "g")]],
    case("adapt-contacts-count-mismatch", ["adapt", "--hand", "inspire", "--object", "{obj}", "--object", "{obj2}",
                                           "--contacts", "{c}", *FAST_ADAPT, "--out", "g.npz"], "--contacts"),
    case("adapt-object-twice", ["adapt", "--hand", "inspire", *OBJ_ARGS, *OBJ_ARGS, *FAST_ADAPT, "--out", "g.npz"], "--object"),
    case("adapt-num-zero", [*ADAPT, "--num", "0", "--out", "g.npz"], "--num"),
    case("adapt-num-negative", [*ADAPT, "--num", "-3", "--out", "g.npz"], "--num"),
    case("adapt-num-huge", [*ADAPT, "--num", "1000000000000", "--out", "g.npz"], "--num"),
    case("adapt-iterations-negative", [*ADAPT, "--iterations", "-5", "--out", "g.npz"], "--iterations"),
    case("adapt-samples-zero", [*ADAPT, "--samples", "0", "--out", "g.npz"], "--samples"),
    case("adapt-oversample-zero", [*ADAPT, "--oversample", "0", "--out", "g.npz"], "--oversample"),
    case("adapt-oversample-huge", [*ADAPT, "--oversample", "65", "--out", "g.npz"], "--oversample"),
    case("adapt-seed-negative", [*ADAPT, "--seed", "-1", "--out", "g.npz"], "--seed"),
    case("adapt-set-no-equals", [*ADAPT, "--set", "adapt.iterations", "--out", "g.npz"], "adapt.iterations"),
    case("adapt-set-no-section", [*ADAPT, "--set", "iterations=5", "--out", "g.npz"], "iterations=5"),
    case("adapt-set-unknown-section", [*ADAPT, "--set", "nosuch.iterations=5", "--out", "g.npz"], "nosuch"),
    case("adapt-set-other-section", [*ADAPT, "--set", "verify.dt=0.1", "--out", "g.npz"], "verify"),
    case("adapt-set-unknown-key", [*ADAPT, "--set", "adapt.nope=1", "--out", "g.npz"], "adapt.nope"),
    case("adapt-set-wrong-type", [*ADAPT, "--set", "adapt.iterations=abc", "--out", "g.npz"], "adapt.iterations"),
    case("adapt-set-float-for-int", [*ADAPT, "--set", "adapt.iterations=1.5", "--out", "g.npz"], "adapt.iterations"),
    case("adapt-set-empty-value", [*ADAPT, "--set", "adapt.iterations=", "--out", "g.npz"], "adapt.iterations"),
    case("adapt-set-nan", [*ADAPT, "--set", "adapt.step_size=nan", "--out", "g.npz"], "adapt.step_size"),
    case("adapt-set-inf", [*ADAPT, "--set", "adapt.temperature=inf", "--out", "g.npz"], "adapt.temperature"),
    case("adapt-set-out-of-range", [*ADAPT, "--set", "adapt.ema=2", "--out", "g.npz"], "adapt.ema"),
    case("adapt-set-weight-unknown", [*ADAPT, "--set", "adapt.weights.bogus=1", "--out", "g.npz"], "bogus"),
    case("adapt-set-prior-scale-zero", [*ADAPT, "--set", "adapt.prior_scale=0", "--out", "g.npz"], "adapt.prior_scale"),
    case("adapt-set-prior-scale-negative", [*ADAPT, "--set", "adapt.prior_scale=-0.02", "--out", "g.npz"], "adapt.prior_scale"),
    case("adapt-set-weight-negative", [*ADAPT, "--set", "adapt.weights.prior=-1", "--out", "g.npz"], "prior"),
    case("adapt-set-weight-not-number", [*ADAPT, "--set", "adapt.weights.prior=abc", "--out", "g.npz"], "prior"),
    case("adapt-set-weight-nan", [*ADAPT, "--set", "adapt.weights.prior=NaN", "--out", "g.npz"], "prior"),
    case("adapt-set-subkey-of-scalar", [*ADAPT, "--set", "adapt.iterations.x=1", "--out", "g.npz"], "adapt.iterations"),
    case("adapt-set-segments-unknown", [*ADAPT, "--set", "adapt.contact_segments=palm", "--out", "g.npz"], "contact_segments"),
    case("adapt-set-init-close-reversed", [*ADAPT, "--set", "adapt.init_close=0.9,0.1", "--out", "g.npz"], "init_close"),
    case("adapt-set-init-close-words", [*ADAPT, "--set", "adapt.init_close=a,b", "--out", "g.npz"], "init_close"),
    case("adapt-option-and-set-conflict", [*ADAPT, "--iterations", "41", "--set", "adapt.iterations=40", "--out", "g.npz"],
         "conflicts with --iterations 41"),
    case("adapt-device-unknown", [*ADAPT, "--device", "tpu", "--out", "g.npz"], "tpu"),
    case("adapt-device-missing-gpu", [*ADAPT, "--device", "cuda:7", "--out", "g.npz"], "cuda:7"),
    case("adapt-out-wrong-ext", [*ADAPT, "--out", "g.txt"], "g.txt"),
    case("adapt-out-is-folder", [*ADAPT, "--out", "g.npz"], "g.npz", mkdir("g.npz")),
    case("adapt-out-parent-is-file", [*ADAPT, "--out", "f/g.npz"], "f/g.npz", touch("f")),
    case("adapt-address-without-ray", [*ADAPT, "--address", "127.0.0.1:1", "--out", "g.npz"], "--address"),
    case("adapt-ray-unreachable", [*ADAPT, "--executor", "ray", "--address", "127.0.0.1:1", "--out", "g.npz"], "127.0.0.1:1"),
    case("adapt-stale-parts-other-settings", [*ADAPT, "--out", "g.npz"], "g.npz.parts",
         stale_parts("g.npz.parts", "cordex-adapt-job", "adapt")),
    case("adapt-stale-parts-corrupt", [*ADAPT, "--out", "g.npz"], "job.json",
         stale_parts("g.npz.parts", "cordex-adapt-job", "adapt", corrupt=True)),
    case("adapt-stale-parts-locked", [*ADAPT, "--out", "g.npz"], "g.npz.parts", stale_parts("g.npz.parts", "cordex-adapt-job",
                                                                                           "adapt"), lock="g.npz.parts/.lock"),
    # --- verify ---------------------------------------------------------------------------------------------
    case("verify-missing", ["verify", "missing.npz", "--out", "r.npz", *FAST_VERIFY], "missing.npz"),
    *[case(f"verify-grasps-{n}", ["verify", "{%s}" % key, "--out", "r.npz", *FAST_VERIFY], "{%s}" % key)
      for n, key in [("empty", "empty_npz"), ("text", "text_npz"), ("truncated", "trunc_npz"), ("no-meta", "nometa_npz"),
                     ("meta-not-json", "meta_notjson_npz"), ("meta-format", "meta_format_npz"), ("newer-version", "meta_v99_npz"),
                     ("missing-array", "missing_q_npz"), ("row-mismatch", "rows_npz"), ("nan-root-pos", "nan_root_npz"),
                     ("wrong-joint-count", "joints7_npz"), ("wrong-joint-count-for-hand", "joints7_meta_npz"),
                     ("zero-quaternion", "zero_quat_npz"), ("q-past-limits", "far_q_npz"), ("dtype-str", "dtype_str_npz"),
                     ("dtype-int", "dtype_int_npz"), ("dtype-object-index", "dtype_oi_npz"),
                     ("object-index-range", "oi_range_npz"), ("object-missing", "obj_missing_npz"),
                     ("quat-shape", "shape_quat_npz"), ("pickled", "pickled_npz"), ("is-results", "r"), ("is-json", "c")]],
    case("verify-wrong-hand", ["verify", "{g}", "--hand", "shadow", "--out", "r.npz", *FAST_VERIFY], "shadow"),
    case("verify-unknown-hand", ["verify", "{g}", "--hand", "robotiq", "--out", "r.npz", *FAST_VERIFY], "robotiq"),
    case("verify-record-out-of-range", ["verify", "{g}", "--record", "5", "--out", "r.npz", *FAST_VERIFY], "--record"),
    case("verify-record-negative", ["verify", "{g}", "--record", "-1", "--out", "r.npz", *FAST_VERIFY], "--record"),
    case("verify-record-words", ["verify", "{g}", "--record", "a,b", "--out", "r.npz", *FAST_VERIFY], "--record"),
    case("verify-max-rotation-negative", ["verify", "{g}", "--max-rotation", "-5", "--out", "r.npz", *FAST_VERIFY],
         "--max-rotation"),
    case("verify-batch-zero", ["verify", "{g}", "--batch", "0", "--out", "r.npz", *FAST_VERIFY], "--batch"),
    case("verify-closing-unknown", ["verify", "{g}", "--set", "verify.closing=bogus", "--out", "r.npz", *FAST_VERIFY], "verify.closing"),
    case("verify-second-opinion-not-bool", ["verify", "{g}", "--set", "verify.second_opinion=maybe", "--out", "r.npz", *FAST_VERIFY],
         "verify.second_opinion"),
    case("verify-second-opinion-of-mujoco-c", ["verify", "{g}", "--set", "verify.backend=mujoco_cpu", "--set", "verify.second_opinion=true",
                                               "--out", "r.npz", *FAST_VERIFY], "verify.second_opinion"),
    case("verify-toward-object-with-clearance", ["verify", "{g}", "--set", "verify.closing=toward_object", "--set",
                                                 "verify.open_clearance=0.0005", "--out", "r.npz", *FAST_VERIFY], "verify.open_clearance"),
    case("verify-close-steps-zero", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY, "--close-steps", "0"], "--close-steps"),
    case("verify-push-steps-negative", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY, "--push-steps", "-1"], "--push-steps"),
    case("verify-epsilon-zero", ["verify", "{g}", "--epsilon", "0", "--out", "r.npz", *FAST_VERIFY], "--epsilon"),
    case("verify-force-negative", ["verify", "{g}", "--force-scale", "-1", "--out", "r.npz", *FAST_VERIFY], "--force-scale"),
    case("verify-displacement-nan", ["verify", "{g}", "--max-displacement", "nan", "--out", "r.npz", *FAST_VERIFY],
         "--max-displacement"),
    case("verify-seed-negative", ["verify", "{g}", "--seed", "-1", "--out", "r.npz", *FAST_VERIFY], "--seed"),
    case("verify-set-direction-unknown", ["verify", "{g}", "--set", "verify.directions=+w", "--out", "r.npz", *FAST_VERIFY],
         "verify.directions"),
    case("verify-set-directions-empty", ["verify", "{g}", "--set", "verify.directions=", "--out", "r.npz", *FAST_VERIFY],
         "verify.directions"),
    case("verify-set-dt-zero", ["verify", "{g}", "--set", "verify.dt=0", "--out", "r.npz", *FAST_VERIFY], "verify.dt"),
    case("verify-set-cone-unknown", ["verify", "{g}", "--set", "verify.cone=square", "--out", "r.npz", *FAST_VERIFY], "verify.cone"),
    case("verify-set-backend-unknown", ["verify", "{g}", "--set", "verify.backend=physx", "--out", "r.npz", *FAST_VERIFY],
         "verify.backend"),
    case("verify-set-bool-for-int", ["verify", "{g}", "--set", "verify.substeps=yes", "--out", "r.npz", *FAST_VERIFY],
         "verify.substeps"),
    case("verify-set-other-section", ["verify", "{g}", "--set", "adapt.iterations=5", "--out", "r.npz", *FAST_VERIFY], "adapt"),
    case("verify-device-unknown", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY, "--device", "tpu"], "tpu"),
    case("verify-device-missing-gpu", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY, "--device", "cuda:7"], "cuda:7"),
    case("verify-out-wrong-ext", ["verify", "{g}", "--out", "r.txt", *FAST_VERIFY], "r.txt"),
    case("verify-out-is-folder", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY], "r.npz", mkdir("r.npz")),
    case("verify-out-parent-is-file", ["verify", "{g}", "--out", "f/r.npz", *FAST_VERIFY], "f/r.npz", touch("f")),
    case("verify-out-is-the-input", ["verify", "g.npz", "--out", "g.npz", *FAST_VERIFY], "g.npz",
         chain(copy("g"), copy("objs"))),
    case("verify-address-without-ray", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY, "--address", "127.0.0.1:1"],
         "--address"),
    case("verify-ray-unreachable", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY, "--executor", "ray", "--address",
                                    "127.0.0.1:1"], "127.0.0.1:1"),
    case("verify-stale-parts-other-settings", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY], "r.npz.parts",
         stale_parts("r.npz.parts", "cordex-verify-job", "verify")),
    case("verify-stale-parts-corrupt", ["verify", "{g}", "--out", "r.npz", *FAST_VERIFY], "job.json",
         stale_parts("r.npz.parts", "cordex-verify-job", "verify", corrupt=True)),
    case("view-results-of-other-grasps", ["view", "{g_other_npz}", "--results", "{r}", "--html", "p.html"], "{r}"),
    case("verify-stale-object-changed", ["verify", "g.npz", "--out", "r.npz", *FAST_VERIFY], "drill_s0_0000.usda",
         chain(copy("g"), copy("objs"), edit("objs/drill_s0_0000.usda", lambda t: t + "\n# edited\n"))),
    # --- render -------------------------------------------------------------------------------------------
    case("render-object-missing", ["render", "--object", "missing.usda", "--out", "d"], "missing.usda"),
    case("render-object-truncated", ["render", "--object", "{trunc_usda}", "--out", "d", "--device", "cpu"], "{trunc_usda}"),
    case("render-object-is-json", ["render", "--object", "{c}", "--out", "d", "--device", "cpu"], "{c}"),
    case("render-object-is-hand", ["render", "--object", "{hand_usd}", "--out", "d", "--device", "cpu"], "{hand_usd}"),
    case("render-object-name-traversal", ["render", "--object", "{obj_evilname_usda}", *RENDER[3:], "--out", "d"],
         "{obj_evilname_usda}"),
    case("render-object-empty-folder", ["render", "--object", "e", "--out", "d"], "e", mkdir("e")),
    case("render-object-twice", [*RENDER, "--object", "{obj}", "--out", "d"], "--object"),
    case("render-views-zero", [*RENDER, "--views", "0", "--out", "d"], "--views"),
    case("render-views-negative", [*RENDER, "--views", "-1", "--out", "d"], "--views"),
    case("render-width-zero", [*RENDER, "--width", "0", "--out", "d"], "--width"),
    case("render-width-huge", [*RENDER, "--width", "100000", "--out", "d"], "--width"),
    case("render-height-tiny", [*RENDER, "--height", "7", "--out", "d"], "--height"),
    case("render-fov-zero", [*RENDER, "--fov", "0", "--out", "d"], "--fov"),
    case("render-fov-huge", [*RENDER, "--fov", "180", "--out", "d"], "--fov"),
    case("render-points-zero", [*RENDER, "--points", "0", "--out", "d"], "--points"),
    case("render-points-huge", [*RENDER, "--points", "70000", "--out", "d"], "--points"),
    case("render-shard-size-zero", [*RENDER, "--shard-size", "0", "--out", "d"], "--shard-size"),
    case("render-seed-negative", [*RENDER, "--seed", "-1", "--out", "d"], "--seed"),
    case("render-noise-unknown", [*RENDER, "--noise", "lidar", "--out", "d"], "--noise"),
    case("render-set-mode-unknown", [*RENDER, "--set", "render.mode=pyramid", "--out", "d"], "render.mode"),
    case("render-set-fov-nan", [*RENDER, "--set", "render.fov_deg=nan", "--out", "d"], "render.fov_deg"),
    case("render-set-unknown-key", [*RENDER, "--set", "render.bogus=1", "--out", "d"], "render.bogus"),
    case("render-device-unknown", [*RENDER, "--device", "tpu", "--out", "d"], "tpu"),
    case("render-out-is-file", [*RENDER, "--out", "f"], "f", touch("f")),
    case("render-out-parent-is-file", [*RENDER, "--out", "f/d"], "f/d", touch("f")),
    case("render-address-without-ray", [*RENDER, "--address", "127.0.0.1:1", "--out", "d"], "--address"),
    case("render-stale-other-settings", [*RENDER[:-2], "--seed", "1", "--device", "cpu", "--out", "ren"], "ren",
         copy("ren")),
    case("render-out-is-objects-folder", ["render", "--object", "objs", "--views", "1", "--width", "16", "--height", "16",
                                          "--points", "16", "--device", "cpu", "--out", "objs"], "objs", copy("objs")),
    case("render-stale-job-corrupt", [*RENDER, "--out", "ren"], "job.json",
         chain(copy("ren"), edit("ren/job.json", lambda t: "{"))),
    case("render-stale-locked", [*RENDER, "--out", "ren"], "ren", copy("ren"), lock="ren/.lock"),
    # --- export-usd -----------------------------------------------------------------------------------------
    case("export-unknown-hand", ["export-usd", "--hand", "robotiq", "--object", "{obj}", "--grasps", "{g}", "--out", "s.usda"],
         "robotiq"),
    case("export-object-missing", ["export-usd", "--hand", "inspire", "--object", "missing.usda", "--grasps", "{g}",
                                   "--out", "s.usda"], "missing.usda"),
    case("export-object-truncated", [*EXPORT[:-1], "{trunc_usda}", "--grasps", "{g}", "--out", "s.usda"], "{trunc_usda}"),
    case("export-object-not-in-grasps", [*EXPORT[:-1], "{obj2}", "--grasps", "{g}", "--out", "s.usda"], "{g}"),
    case("export-grasps-missing", [*EXPORT, "--grasps", "missing.npz", "--out", "s.usda"], "missing.npz"),
    case("export-grasps-no-rows", [*EXPORT, "--grasps", "{g_zero_npz}", "--out", "s.usda"], "{g_zero_npz}: holds no grasps"),
    case("export-all-grasps-no-rows", [*EXPORT, "--grasps", "{g_zero_npz}", "--all", "--out", "sd"], "{g_zero_npz}: holds no grasps"),
    *[case(f"export-grasps-{n}", [*EXPORT, "--grasps", "{%s}" % key, "--out", "s.usda"], "{%s}" % key)
      for n, key in [("text", "text_npz"), ("truncated", "trunc_npz"), ("nan-root-pos", "nan_root_npz"),
                     ("wrong-joint-count", "joints7_npz"), ("wrong-joint-count-for-hand", "joints7_meta_npz"),
                     ("zero-quaternion", "zero_quat_npz"), ("q-past-limits", "far_q_npz"), ("dtype-str", "dtype_str_npz"),
                     ("object-index-range", "oi_range_npz"), ("is-results", "r")]],
    case("export-wrong-hand", ["export-usd", "--hand", "shadow", "--object", "{obj}", "--grasps", "{g}", "--out", "s.usda"],
         "{g}"),
    case("export-index-out-of-range", [*EXPORT, "--grasps", "{g}", "--index", "5", "--out", "s.usda"], "--index"),
    case("export-index-negative", [*EXPORT, "--grasps", "{g}", "--index", "-1", "--out", "s.usda"], "--index"),
    case("export-contacts-missing", [*EXPORT, "--grasps", "{g}", "--contacts", "missing.json", "--out", "s.usda"], "missing.json"),
    case("export-contacts-of-other-object", [*EXPORT, "--grasps", "{g}", "--contacts", "{c_other_json}", "--out", "s.usda"],
         "{c_other_json}"),
    case("export-contacts-bad", [*EXPORT, "--grasps", "{g}", "--contacts", "{c_finger_json}", "--out", "s.usda"],
         "{c_finger_json}"),
    case("export-out-wrong-ext", [*EXPORT, "--grasps", "{g}", "--out", "s.txt"], "s.txt"),
    case("export-out-is-folder", [*EXPORT, "--grasps", "{g}", "--out", "s.usda"], "s.usda", mkdir("s.usda")),
    case("export-out-parent-is-file", [*EXPORT, "--grasps", "{g}", "--out", "f/s.usda"], "f/s.usda", touch("f")),
    case("export-all-out-is-file", [*EXPORT, "--grasps", "{g}", "--all", "--out", "f"], "f", touch("f")),
    case("export-out-is-the-object", ["export-usd", "--hand", "inspire", "--object", "objs/drill_s0_0000.usda", "--grasps", "g.npz",
                                      "--out", "objs/drill_s0_0000.usda"], "drill_s0_0000.usda", chain(copy("g"), copy("objs"))),
    # --- snapshot -------------------------------------------------------------------------------------------
    *[case(f"snapshot-grasps-{n}", [*SNAPSHOT, "{%s}" % key, "--out", "s.png"], "{%s}" % key)
      for n, key in [("q-past-limits", "far_q_npz"), ("wrong-joint-count", "joints7_npz"),
                     ("wrong-joint-count-for-hand", "joints7_meta_npz")]],
    case("snapshot-q-past-limits-names-grasp", [*SNAPSHOT, "{far_q_npz}", "--out", "s.png"], "{far_q_npz} grasp 0: joint values"),
    case("snapshot-q-past-limits-says-clamp", [*SNAPSHOT, "{far_q_npz}", "--out", "s.png"], "--clamp"),
    case("snapshot-q-past-limits-set-no-clamp", [*SNAPSHOT, "{far_q_npz}", "--no-clamp", "--out", "s.png"], "{far_q_npz} grasp 0"),
    # --- view -----------------------------------------------------------------------------------------------
    case("view-missing", ["view", "missing.usda", "--html", "p.html"], "missing.usda"),
    case("view-truncated-usd", ["view", "{trunc_usda}", "--html", "p.html"], "{trunc_usda}"),
    case("view-text-npz", ["view", "{text_npz}", "--html", "p.html"], "{text_npz}"),
    case("view-empty-npz", ["view", "{empty_npz}", "--html", "p.html"], "{empty_npz}"),
    case("view-grasps-no-rows", ["view", "{g_zero_npz}", "--html", "p.html"], "{g_zero_npz}: holds no grasps"),
    case("view-object-grasps-no-rows", ["view", "{obj}", "--grasps", "{g_zero_npz}", "--html", "p.html"], "{g_zero_npz}: holds no grasps"),
    case("view-json-target", ["view", "{c}", "--html", "p.html"], "{c}"),
    case("view-nan-grasps", ["view", "{nan_root_npz}", "--html", "p.html"], "{nan_root_npz}"),
    case("view-zero-quat-grasps", ["view", "{zero_quat_npz}", "--html", "p.html"], "{zero_quat_npz}"),
    case("view-wrong-joint-count", ["view", "{joints7_meta_npz}", "--html", "p.html"], "{joints7_meta_npz}"),
    case("view-q-past-limits", ["view", "{far_q_npz}", "--html", "p.html"], "{far_q_npz}"),
    case("view-grasps-wrong-hand", ["view", "{g}", "--hand", "shadow", "--html", "p.html"], "{g}"),
    case("view-index-out-of-range", ["view", "{g}", "--index", "5", "--html", "p.html"], "--index"),
    case("view-index-negative", ["view", "{g}", "--index", "-1", "--html", "p.html"], "--index"),
    case("view-results-short", ["view", "{g}", "--results", "{r_short_npz}", "--html", "p.html"], "{r_short_npz}"),
    case("view-results-is-grasps", ["view", "{g}", "--results", "{g_copy_npz}", "--html", "p.html"], "{g_copy_npz}"),
    case("view-results-missing", ["view", "{g}", "--results", "missing.npz", "--html", "p.html"], "missing.npz"),
    case("view-contacts-missing", ["view", "{obj}", "--contacts", "missing.json", "--html", "p.html"], "missing.json"),
    case("view-contacts-of-other-object", ["view", "{obj}", "--contacts", "{c_other_json}", "--html", "p.html"], "{c_other_json}"),
    case("view-grasps-contacts-of-other-object", ["view", "{g}", "--contacts", "{c_other_json}", "--html", "p.html"],
         "{c_other_json}"),
    case("view-contacts-bad", ["view", "{obj}", "--contacts", "{c_normal_json}", "--html", "p.html"], "{c_normal_json}"),
    case("view-grasps-not-of-object", ["view", "{obj2}", "--grasps", "{g}", "--html", "p.html"], "{g}"),
    case("view-recording-bad", ["view", "{r_recordings_rec_bad_npz}", "--html", "p.html"], "{r_recordings_rec_bad_npz}"),
    case("view-recording-option-bad", ["view", "{obj}", "--recording", "{text_npz}", "--html", "p.html"], "{text_npz}"),
    case("view-scene-missing-assets", ["view", "{lone_scene}", "--html", "p.html"], "{lone_scene}"),
    case("view-html-is-folder", ["view", "{obj}", "--html", "p.html"], "p.html", mkdir("p.html")),
    case("view-html-wrong-ext", ["view", "{obj}", "--html", "p.txt"], "p.txt"),
    case("view-html-parent-is-file", ["view", "{obj}", "--html", "f/p.html"], "f/p.html", touch("f")),
    case("view-port-huge", ["view", "{obj}", "--port", "70000"], "--port"),
    case("view-port-zero", ["view", "{obj}", "--port", "0"], "--port"),
    # --- predict --------------------------------------------------------------------------------------------
    case("predict-save-observation-is-out", ["predict", "--checkpoint", "none.pt", "--object", "{obj}", "--out", "same.npz",
                                             "--save-observation", "same.npz"], "--save-observation same.npz: is also --out same.npz"),
    case("predict-save-observation-is-out-other-spelling", ["predict", "--checkpoint", "none.pt", "--object", "{obj}", "--out",
                                                            "same.npz", "--save-observation", "./same.npz"], "is also --out same.npz"),
    # --- run ------------------------------------------------------------------------------------------------
    case("run-count-negative", ["run", "--out", "o", *CHEAP_RUN, "--count", "-1"], "--count"),
    case("run-grasps-negative", ["run", "--out", "o", *CHEAP_RUN, "--grasps", "-1"], "--grasps"),
    case("run-iterations-negative", ["run", "--out", "o", *CHEAP_RUN, "--iterations", "-5"], "--iterations"),
    case("run-views-zero", ["run", "--out", "o", *CHEAP_RUN, "--views", "0"], "--views"),
    case("run-seed-negative", ["run", "--out", "o", *CHEAP_RUN, "--seed", "-1"], "--seed"),
    case("run-unknown-category", ["run", "--out", "o", *CHEAP_RUN, "--category", "toaster"], "toaster"),
    case("run-unknown-hand", ["run", "--out", "o", *CHEAP_RUN, "--hand", "robotiq"], "robotiq"),
    case("run-from-unknown-stage", ["run", "--out", "o", *CHEAP_RUN, "--from", "bake"], "bake"),
    case("run-device-unknown", ["run", "--out", "o", *CHEAP_RUN, "--device", "tpu"], "tpu"),
    case("run-device-missing-gpu", ["run", "--out", "o", *CHEAP_RUN, "--device", "cuda:7"], "cuda:7"),
    case("run-address-without-ray", ["run", "--out", "o", *CHEAP_RUN, "--address", "127.0.0.1:1"], "--address"),
    case("run-ray-unreachable", ["run", "--out", "o", *CHEAP_RUN, "--executor", "ray", "--address", "127.0.0.1:1"],
         "127.0.0.1:1"),
    case("run-out-is-file", ["run", "--out", "f", *CHEAP_RUN], "f", touch("f")),
    case("run-out-parent-is-file", ["run", "--out", "f/o", *CHEAP_RUN], "f/o", touch("f")),
    case("run-out-not-a-run", ["run", "--out", "objs", *CHEAP_RUN], "objs", copy("objs")),
    case("run-set-unknown-section", ["run", "--out", "o", *CHEAP_RUN, "--set", "nosuch.x=1"], "nosuch"),
    case("run-set-no-equals", ["run", "--out", "o", *CHEAP_RUN, "--set", "adapt.iterations"], "adapt.iterations"),
    case("run-set-wrong-type", ["run", "--out", "o", *CHEAP_RUN, "--set", "adapt.iterations=abc"], "adapt.iterations"),
    case("run-set-unknown-key", ["run", "--out", "o", *CHEAP_RUN, "--set", "verify.nope=1"], "verify.nope"),
    case("run-set-split-over-one", ["run", "--out", "o", *CHEAP_RUN, "--set", "split.val_fraction=0.6",
                                    "--set", "split.test_fraction=0.6"], "split"),
    case("run-set-hand-unknown", ["run", "--out", "o", "--count", "1", "--category", "drill", "--no-adapt", "--no-render",
                                  "--no-newton", "--no-verify", "--set", "run.hands=robotiq"], "robotiq"),
    case("run-set-category-unknown", ["run", "--out", "o", "--count", "1", "--hand", "inspire", "--no-adapt", "--no-render",
                                      "--no-newton", "--no-verify", "--set", "objects.categories=toaster"], "toaster"),
    case("run-set-render-width-zero", ["run", "--out", "o", *CHEAP_RUN, "--set", "render.width=0"], "render.width"),
    case("run-stale-other-settings", ["run", "--out", "myrun", *CHEAP_RUN, "--seed", "3"], "myrun", copy("run")),
    case("run-stale-manifest-corrupt", ["run", "--out", "myrun", *CHEAP_RUN], "run.json",
         chain(copy("run"), edit("myrun/run.json", lambda t: t[: len(t) // 3]))),
    case("run-stale-manifest-newer", ["run", "--out", "myrun", *CHEAP_RUN], "run.json",
         chain(copy("run"), edit_json("myrun/run.json", _v99))),
    case("run-stale-manifest-shards-text", ["run", "--out", "myrun", *CHEAP_RUN], "stages.objects.shards",
         chain(copy("run"), edit_json("myrun/run.json", _stage_field("objects", "shards", "oops")))),
    case("run-stale-manifest-status-unknown", ["run", "--out", "myrun", *CHEAP_RUN], "stages.objects.status",
         chain(copy("run"), edit_json("myrun/run.json", _stage_field("objects", "status", "banana")))),
    case("run-stale-manifest-seconds-text", ["run", "--out", "myrun", *CHEAP_RUN], "stages.objects.seconds",
         chain(copy("run"), edit_json("myrun/run.json", _stage_field("objects", "seconds", "slow")))),
    case("run-stale-object-changed", ["run", "--out", "myrun", *CHEAP_RUN], "drill_s0_0000.usda",
         chain(copy("run"), edit("myrun/objects/drill/drill_s0_0000.usda", lambda t: t + "\n# edited\n"))),
    case("run-stale-contacts-changed", ["run", "--out", "myrun", *CHEAP_RUN], "drill_s0_0000.json",
         chain(copy("run"), edit("myrun/contacts/drill_s0_0000.json", lambda t: t.replace("0.", "0.1", 1)))),
    case("run-stale-locked", ["run", "--out", "myrun", *CHEAP_RUN], "myrun", copy("run"), lock="myrun/.lock"),
]


def _fmt(s: str, inp: dict) -> str:
    return s.format_map(inp) if "{" in s else s


# A case costs ~0.6 s as a fresh ``python -m cordex_warp.cli`` (0.4 s of it importing Warp and the
# CLI): too slow for the corpus. So a small server imports the CLI once and forks one child per case
# that runs ``cordex_warp.cli.main()`` as the ``cordex`` console script does;
# the child is a process of its own (own state, its stderr and exit status seen at the file
# descriptor level, Python's own traceback on an uncaught exception, atexit handlers run), only
# without paying the imports again. CORDEX_BAD_INPUT_SUBPROCESS=1 runs every case as a fresh
# interpreter instead.
_SERVER = r"""
import atexit, json, os, signal, sys, time, traceback
import cordex_warp.cli  # noqa: F401  (the imports every case shares)
for line in sys.stdin:
    req = json.loads(line)
    sys.stdout.flush(); sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            os.setsid()
            os.chdir(req["cwd"])
            fd0 = os.open(os.devnull, os.O_RDONLY)
            fd1 = os.open(req["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            fd2 = os.open(req["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(fd0, 0); os.dup2(fd1, 1); os.dup2(fd2, 2)
            sys.argv = ["cordex", *req["argv"]]
            try:
                cordex_warp.cli.main()  # what the `cordex` console script runs
                code = 0
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else (print(e.code, file=sys.stderr) or 1))
            except BaseException:
                traceback.print_exc()
                code = 1
            try:
                atexit._run_exitfuncs()
            except BaseException:
                traceback.print_exc()
            sys.stdout.flush(); sys.stderr.flush()
        finally:
            os._exit(code)
    t0, rc, timed_out = time.monotonic(), None, False
    while rc is None:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            rc = os.waitstatus_to_exitcode(status)
        elif time.monotonic() - t0 > req["timeout"]:
            timed_out = True
            try:
                os.killpg(pid, signal.SIGKILL)
            except OSError:
                pass
            rc = os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])
        else:
            time.sleep(0.005)
    print(json.dumps({"rc": rc, "timed_out": timed_out}), flush=True)
"""


@pytest.fixture(scope="module")
def cordex_runner():
    """run(argv, cwd, logs) -> (returncode, stdout, stderr) of ``cordex *argv`` in ``cwd``."""
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    if os.environ.get("CORDEX_BAD_INPUT_SUBPROCESS"):
        def run(argv, cwd, logs):
            proc = subprocess.Popen([sys.executable, "-m", "cordex_warp.cli", *argv], cwd=cwd, env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True, start_new_session=True)
            try:
                out, err = proc.communicate(timeout=CASE_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                out, err = proc.communicate()
                err += f"\n[test: killed after {CASE_TIMEOUT_S} s]"
            return proc.returncode, out, err

        yield run
        return
    server = subprocess.Popen([sys.executable, "-c", _SERVER], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def run(argv, cwd, logs):
        o, e = os.path.join(logs, "stdout.txt"), os.path.join(logs, "stderr.txt")
        server.stdin.write(json.dumps({"argv": list(argv), "cwd": str(cwd), "stdout": o, "stderr": e,
                                       "timeout": CASE_TIMEOUT_S}) + "\n")
        server.stdin.flush()
        reply = server.stdout.readline()
        assert reply, "the case server died"
        r = json.loads(reply)
        out, err = open(o).read(), open(e).read()
        if r["timed_out"]:
            err += f"\n[test: killed after {CASE_TIMEOUT_S} s]"
        return r["rc"], out, err

    yield run
    server.stdin.close()
    server.wait(timeout=30)


@pytest.mark.parametrize("argv,needle,setup,lock", CASES)
def test_bad_input(inputs, cordex_runner, tmp_path, argv, needle, setup, lock):
    work = tmp_path / "work"
    work.mkdir()
    if setup is not None:
        setup(str(work), inputs)
    argv = [_fmt(a, inputs) for a in argv]
    needle = _fmt(needle, inputs)
    with _flock(str(work / lock)) if lock else contextlib.nullcontext():
        before_in, before_work = _snapshot(inputs["IN"]), _snapshot(work)
        rc, out, err = cordex_runner(argv, work, str(tmp_path))
    lines = [ln for ln in err.splitlines() if ln.strip()]
    files = {"work": _diff(before_work, _snapshot(work)), "inputs": _diff(before_in, _snapshot(inputs["IN"]))}
    report = (f"\ncordex {' '.join(argv)}\n  exit {rc}\n  stderr ({len(lines)} lines):\n    "
              + "\n    ".join(ln[:300] for ln in lines[-25:]) + f"\n  stdout: {out[-500:]!r}\n  files: {files}")
    problems = []
    if rc != 2:
        problems.append(f"exit status {rc}, not 2")
    if "Traceback" in err or "Traceback" in out:
        problems.append("a Python traceback")
    if len(lines) != 1 or not lines[0].startswith("error:"):
        problems.append(f"{len(lines)} stderr lines, not one 'error:' line")
    elif needle not in lines[0]:
        problems.append(f"the error line does not name {needle!r}")
    if any(files["work"].values()) or any(files["inputs"].values()):
        problems.append("files left behind or changed")
    assert not problems, "; ".join(problems) + report


# ----------------------------------------------------------------------------------- failed writes
# A write that fails after the up-front checks (disk full, a file size limit, a read-only or
# protected place) is bad input too: one error: line naming the file (or the command), exit 2, and
# no partial output or temporary file left. The file size limit (RLIMIT_FSIZE, SIGXFSZ ignored)
# makes every write past WRITE_LIMIT bytes fail with EFBIG "File too large", in Python's writers
# and in the USD library's alike.
WRITE_LIMIT = 8192


def _limit_file_size():
    import resource

    resource.setrlimit(resource.RLIMIT_FSIZE, (WRITE_LIMIT, WRITE_LIMIT))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # stays ignored across exec: the write fails instead


@pytest.mark.parametrize("argv,needle", [
    pytest.param(["hands", "export", "shadow", "--format", "usd", "--out", "h.usda"], "h.usda: File too large", id="usd"),
    pytest.param(["hands", "export", "shadow", "--format", "urdf", "--out", "h.urdf"], "h.urdf: File too large", id="text"),
    pytest.param([*EXPORT, "--grasps", "{g}", "--out", "s.usda"], "inspire.usda: File too large", id="export-usd"),
    pytest.param(["verify", "{g}", "--out", "r.npz", *FAST_VERIFY, "--record", "0"], "File too large", id="verify"),
])
def test_write_failure_file_too_large(inputs, tmp_path, argv, needle):
    argv = [_fmt(a, inputs) for a in argv]
    before = _snapshot(inputs["IN"])
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    r = subprocess.run([sys.executable, "-m", "cordex_warp.cli", *argv], cwd=tmp_path, capture_output=True, text=True, env=env,
                       preexec_fn=_limit_file_size, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], r.stderr[-3000:]
    assert os.listdir(tmp_path) == [] and _snapshot(inputs["IN"]) == before  # no partial output, no temporary file


@pytest.mark.parametrize("argv,target,kept", [
    pytest.param(["verify", "{g}", "--out", "r.npz", *FAST_VERIFY, "--record", "0", "--json"], "r.npz",
                 ["r.npz.parts", "r.recordings"], id="verify-results"),
    pytest.param(["contacts", "from-regions", "{obj}", "--out", "c.json"], "c.json", [], id="contacts-json"),
])
def test_write_failure_disk_full(inputs, tmp_path, monkeypatch, capsys, argv, target, kept):
    """The disk fills up while the output itself is written (its temporary file, after the stage's work).
    A resumable job keeps its finished work (``kept``: the batches and recordings) for a rerun, which then
    only merges them."""
    import builtins
    import errno

    from cordex_warp import cli, npz_io

    class _Full:
        def __init__(self, f):
            self._f = f

        def write(self, data):
            self._f.write(bytes(data)[:16])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __getattr__(self, name):
            return getattr(self._f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._f.close()

    def full_open(path, mode="r", *a, **k):
        f = builtins.open(path, mode, *a, **k)
        return _Full(f) if os.path.basename(path).startswith(f".{target}.tmp") else f

    monkeypatch.setattr(npz_io, "open", full_open, raising=False)
    monkeypatch.chdir(tmp_path)
    rc = cli.main.main([_fmt(a, inputs) for a in argv], standalone_mode=False)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert lines[0].endswith(f"{target}: No space left on device"), err
    assert sorted(os.listdir(tmp_path)) == kept  # no output, partial or whole
    assert not [n for _, _, files in os.walk(tmp_path) for n in files if npz_io.is_temp_name(n)]  # no temporary file
    if kept:  # the rerun, with space again, finishes from the kept work
        monkeypatch.delattr(npz_io, "open")
        assert cli.main.main([_fmt(a, inputs) for a in argv], standalone_mode=False) in (0, None), capsys.readouterr().err
        assert sorted(os.listdir(tmp_path)) == sorted([target, *(k for k in kept if not k.endswith(".parts"))])


def test_write_failure_new_usd_stage(inputs, tmp_path, monkeypatch, capsys):
    """The disk is full when a scene's stage is created on disk (its temporary file exists, but the layer
    cannot be written): the temporary file goes again, and the error names the scene."""
    import errno

    from pxr import Usd

    from cordex_warp import cli

    def create_new(path):
        with open(path, "w") as fh:
            fh.write("#usda 1.0\n")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)

    monkeypatch.setattr(Usd.Stage, "CreateNew", staticmethod(create_new))
    monkeypatch.chdir(tmp_path)
    argv = ["export-usd", "--hand", inputs["hand_usd"], "--object", inputs["obj"], "--grasps", inputs["g"], "--out", "s.usda"]
    rc = cli.main.main(argv, standalone_mode=False)
    err = capsys.readouterr().err
    assert rc == 2 and [ln for ln in err.splitlines() if ln.strip()] == [f"error: {tmp_path / 's.usda'}: No space left on device"], err
    assert os.listdir(tmp_path) == []
