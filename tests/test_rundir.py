"""The run directory and the job runner: kill -9 and resume, moved runs, locks, bad manifests and files."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from cordex_warp.errors import CordexError

# a small run: three objects, one hand, short optimisation and verification, many small shards (verify: batches of
# 4 grasps, so two objects of two grasps in the first, the third in the second)
SETTINGS = ["--count", "1", "--hand", "inspire", "--grasps", "2", "--iterations", "10", "--views", "4", "--no-newton",
            "--set", "adapt.objects_per_shard=1", "--set", "adapt.num_samples=256", "--set", "verify.close_steps=10",
            "--set", "verify.push_steps=10", "--set", "verify.batch=4", "--set", "render.width=48",
            "--set", "render.height=32", "--set", "render.points=64", "--set", "render.shard_size=1"]
ARGS = ["--category", "drill", "--category", "hammer", "--category", "syringe", *SETTINGS]


def cordex(*args, check=True, without=(), **kw):
    """``cordex ARGS`` in a fresh process; ``without``: modules whose import fails there (made unimportable first)."""
    head = ["-m", "cordex_warp.cli"] if not without else \
        ["-c", f"import runpy, sys; sys.modules.update(dict.fromkeys({list(without)!r})); sys.argv[0] = 'cordex'; "
               "runpy.run_module('cordex_warp.cli', run_name='__main__')"]
    r = subprocess.run([sys.executable, *head, *map(str, args)], capture_output=True, text=True, **kw)
    if check:
        assert r.returncode == 0, r.stderr[-3000:]
    return r


def artefacts(root) -> dict:
    """{relative path: bytes} of every file a run wrote, but its manifest, journal and lock (they hold times)."""
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            rel = os.path.relpath(os.path.join(d, f), root)
            if rel in ("run.json", ".lock") or rel.startswith("journal"):
                continue
            out[rel] = open(os.path.join(d, f), "rb").read()
    return out


def kill_during(run_dir, stage, device):
    """Start `cordex run`, SIGKILL it once a shard of ``stage`` is recorded (mid-stage); return the stage's status then."""
    journal = os.path.join(run_dir, "journal", f"{stage}.jsonl")
    p = subprocess.Popen([sys.executable, "-m", "cordex_warp.cli", "run", "--out", str(run_dir), *ARGS, "--device", device,
                          "--json"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while p.poll() is None and time.time() - t0 < 600:
        if os.path.exists(journal) and os.path.getsize(journal) > 0:
            p.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    p.wait()
    assert p.returncode == -signal.SIGKILL, f"the run ended before a shard of {stage} was recorded"
    return json.load(open(os.path.join(run_dir, "run.json")))["stages"][stage]["status"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory, device):
    """An uninterrupted run."""
    root = tmp_path_factory.mktemp("ref") / "run"
    cordex("run", "--out", root, *ARGS, "--device", device, "--json")
    return root


def test_kill_9_during_each_stage_then_resume_gives_the_same_bytes(reference, tmp_path, device, on_cpu):
    run = tmp_path / "run"
    for stage in ("objects", "adapt", "verify", "render"):
        assert kill_during(run, stage, device) == "running", stage  # killed with the stage half done
        assert os.path.exists(run / "journal" / f"{stage}.jsonl")
    s = json.loads(cordex("run", "--out", run, *ARGS, "--device", device, "--json").stdout)
    assert all(v["ran"] == 0 for k, v in s["stages"].items() if k in ("objects", "adapt", "verify")), s["stages"]
    assert s["stages"]["render"]["reused"] > 0 and s["stages"]["render"]["ran"] > 0
    ref, got = artefacts(reference), artefacts(run)
    assert sorted(ref) == sorted(got)
    assert not [f for f in got if ".tmp" in f] and not os.path.exists(run / "journal")
    if on_cpu:
        assert [f for f in ref if ref[f] != got[f]] == []
    st = json.loads(cordex("status", run, "--json").stdout)
    assert all(x["status"] == "done" for x in st["stages"])


def test_a_run_moved_elsewhere_resumes_there(reference, tmp_path, device):
    moved = tmp_path / "elsewhere" / "run"
    shutil.copytree(reference, moved)  # new times, same bytes: re-hashed, then trusted
    s = json.loads(cordex("run", "--out", moved, *ARGS, "--device", device, "--json").stdout)
    assert all(v["ran"] == 0 for v in s["stages"].values())
    man = json.load(open(moved / "run.json"))
    text = json.dumps(man)
    assert str(reference) not in text and str(moved) not in text  # nothing absolute inside
    assert man["objects"]["drill_s0_0000"]["path"] == "objects/drill/drill_s0_0000.usda"
    assert {o["split"] for o in man["objects"].values()} <= {"train", "val", "test"}


def test_second_process_on_a_run_refuses(reference, tmp_path, device):
    from cordex_warp.rundir import RunDir

    run = RunDir.open(str(reference))
    with run.lock():
        r = cordex("run", "--out", reference, *ARGS, "--device", device, check=False)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "in use by another cordex process" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def _copy(reference, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    return run


def _recorded_mtime(run, stage, rel) -> int:
    shards = json.load(open(run / "run.json"))["stages"][stage]["shards"]
    return next(r["outputs"][rel]["mtime_ns"] for r in shards.values() if rel in r["outputs"])


def _refused(run, device, *needles, extra=()):
    before = artefacts(run)
    r = cordex("run", "--out", run, *ARGS, *extra, "--device", device, check=False)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]
    assert artefacts(run) == before  # nothing written, nothing overwritten
    return lines[0]


def test_bad_run_directories_are_refused_with_what_to_do(reference, tmp_path, device):
    run = _copy(reference, tmp_path)
    man = json.load(open(run / "run.json"))
    # written by a newer cordex
    json.dump({**man, "version": 99}, open(run / "run.json", "w"))
    _refused(run, device, "run.json", "newer cordex", "upgrade")
    # a manifest that does not parse
    open(run / "run.json", "w").write('{"format": "cordex-run", "version": 1, "stages": {')
    _refused(run, device, "run.json", "does not parse")
    # not a run manifest at all
    json.dump({"format": "something-else"}, open(run / "run.json", "w"))
    _refused(run, device, "run.json", "not a cordex run directory manifest")
    json.dump(man, open(run / "run.json", "w"))
    # a shard whose content no longer matches its recorded hash
    g = run / "grasps" / "inspire" / "hammer_s0_0000.npz"
    data = open(g, "rb").read()
    open(g, "wb").write(data[:-1] + bytes([data[-1] ^ 1]))
    _refused(run, device, str(g), "changed since stage 'adapt' wrote it", "--from")
    # the same edit with the file's size and time kept: its own stage trusts those, the stage reading it hashes it
    os.utime(g, ns=(os.stat(g).st_atime_ns, _recorded_mtime(run, "adapt", "grasps/inspire/hammer_s0_0000.npz")))
    man_before = json.load(open(run / "run.json"))
    _refused(run, device, str(g), "changed since stage 'adapt' wrote it", "--from adapt")
    assert {k: v["status"] for k, v in json.load(open(run / "run.json"))["stages"].items()} == \
        {k: v["status"] for k, v in man_before["stages"].items()}  # no stage marked running by the refusal
    open(g, "wb").write(data)
    # an object file changed after it was registered
    o = run / "objects" / "drill" / "drill_s0_0000.usda"
    text = open(o).read()
    open(o, "w").write(text.replace("cordex", "cordeX", 1))
    _refused(run, device, str(o), "changed since", "--from objects")
    open(o, "w").write(text)
    # other settings
    _refused(run, device, "adapt.iterations", "--restart", extra=("--iterations", "11"))
    # everything restored: resumes with nothing to do
    s = json.loads(cordex("run", "--out", run, *ARGS, "--device", device, "--json").stdout)
    assert all(v["ran"] == 0 for v in s["stages"].values())


def test_a_run_made_before_a_setting_existed_resumes_at_its_default(reference, tmp_path, device):
    """A run directory written by an older cordex, before ``verify.multiccd`` and ``adapt.weights.sqz`` existed
    (their keys gone from its records): resumed with nothing to do while they are at their defaults, refused
    naming the setting when one is not."""
    from cordex_warp.config import settings_hash

    run = _copy(reference, tmp_path)
    man = json.load(open(run / "run.json"))
    for stage, path in (("verify", ("verify", "multiccd")), ("adapt", ("adapt", "weights", "sqz"))):
        rec = man["stages"][stage]
        d = rec["settings"]
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]
        rec["settings_hash"] = settings_hash(rec["settings"])
    json.dump(man, open(run / "run.json", "w"))
    s = json.loads(cordex("run", "--out", run, *ARGS, "--device", device, "--json").stdout)
    assert all(v["ran"] == 0 for v in s["stages"].values())
    _refused(run, device, "verify.multiccd", "--restart", extra=("--set", "verify.multiccd=true"))
    _refused(run, device, "adapt.weights.sqz", "--restart", extra=("--set", "adapt.weights.sqz=5"))
    # before the power starts existed the adaptation made none: such a run's grasps are not this default's
    man = json.load(open(run / "run.json"))
    rec = man["stages"]["adapt"]
    del rec["settings"]["adapt"]["init_palm"]
    rec["settings_hash"] = settings_hash(rec["settings"])
    json.dump(man, open(run / "run.json", "w"))
    _refused(run, device, "adapt.init_palm", "--from adapt")
    s = json.loads(cordex("run", "--out", run, *ARGS, "--set", "adapt.init_palm=0", "--device", device, "--json").stdout)
    assert all(v["ran"] == 0 for v in s["stages"].values())  # at the old value it is the same work


def test_not_a_run_directory(tmp_path, device):
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "notes.txt").write_text("mine")
    r = cordex("run", "--out", tmp_path / "stuff", *ARGS, "--device", device, check=False)
    assert r.returncode == 2 and "not a run directory" in r.stderr and os.listdir(tmp_path / "stuff") == ["notes.txt"]
    (tmp_path / "file").write_text("x")
    r = cordex("run", "--out", tmp_path / "file", check=False)
    assert r.returncode == 2 and "is a file" in r.stderr
    r = cordex("status", tmp_path / "nothing", check=False)
    assert r.returncode == 2 and "not a run directory" in r.stderr


def test_restart_and_from_redo_exactly_what_depends(reference, tmp_path, device, on_cpu):
    from cordex_warp.pipeline import downstream

    assert downstream("adapt") == ["adapt", "verify", "scenes"]
    assert downstream("objects") == ["objects", "check", "split", "contacts", "adapt", "verify", "scenes", "render"]
    run = _copy(reference, tmp_path)
    s = json.loads(cordex("run", "--out", run, *ARGS, "--from", "render", "--device", device, "--json").stdout)
    assert {k for k, v in s["stages"].items() if v["ran"]} == {"render"}
    s = json.loads(cordex("run", "--out", run, *ARGS, "--restart", "--device", device, "--json").stdout)
    assert all(v["reused"] == 0 for v in s["stages"].values())
    if on_cpu:
        assert artefacts(run) == artefacts(reference)
    r = cordex("run", "--out", run, *ARGS, "--from", "train", check=False)
    assert r.returncode == 2 and "not a stage" in r.stderr


def test_split_is_deterministic_and_follows_the_fractions():
    from cordex_warp.rundir import SplitConfig, assign_split

    objs = [(f"drill_s0_{i:04d}", "drill") for i in range(100)] + [(f"hammer_s0_{i:04d}", "hammer") for i in range(20)]
    a = assign_split(objs, SplitConfig())
    assert a == assign_split(list(reversed(objs)), SplitConfig())
    drill = [a[i] for i, c in objs if c == "drill"]
    assert drill.count("test") == 3 and drill.count("val") == 2 and drill.count("train") == 95  # the paper's 2 / 3 of 100
    b = assign_split(objs, SplitConfig(seed=1))
    assert b != a and sorted(b.values()) == sorted(a.values())
    with pytest.raises(CordexError, match="<= 1"):
        SplitConfig(val_fraction=0.6, test_fraction=0.6)


def test_ledger_survives_a_torn_journal_line(tmp_path):
    from cordex_warp.jobs import Ledger, Shard, StageJob, run_stage

    calls = []

    def fn(ctx, shard, settings):
        calls.append(shard.key)
        open(ctx.path(shard.outputs[0]), "w").write(shard.key)
        return {"k": shard.key}

    job = StageJob(name="t", settings={"a": 1}, fn=fn,
                   shards=tuple(Shard(key=f"s{i}", args={"i": i}, outputs=(f"o{i}.txt",)) for i in range(3)))
    led = Ledger.read(str(tmp_path), "m.json", "test", 1, "test")
    led.data["stages"]["t"] = {"settings": {"a": 1}, "settings_hash": __import__("cordex_warp.config").config.settings_hash({"a": 1})}
    open(tmp_path / "o0.txt", "w").write("s0")
    led.append("t", {"key": "s0", "args_hash": job.shards[0].args_hash, "inputs": {},
                     "outputs": {"o0.txt": __import__("cordex_warp.jobs").jobs.HASHES.record(str(tmp_path / "o0.txt"))},
                     "summary": {"k": "s0"}})
    with open(led.journal_path("t"), "ab") as f:
        f.write(b'{"key": "s1", "args_ha')  # killed mid-line
    with led.lock():
        r = run_stage(led, job)
    assert calls == ["s1", "s2"] and r.reused == 1 and r.summaries["s0"] == {"k": "s0"}
    assert json.load(open(tmp_path / "m.json"))["stages"]["t"]["status"] == "done"


def test_scenes_show_each_objects_best_verified_grasp(reference):
    import numpy as np

    from cordex_warp.grasps import GraspSet
    from cordex_warp.scenes.usd_io import get_attr, open_stage
    from cordex_warp.verify import VerifyResults

    man = json.load(open(reference / "run.json"))
    for oid in man["objects"]:
        gs = GraspSet.load(str(reference / "grasps" / "inspire" / f"{oid}.npz"))
        ok = VerifyResults.load(str(reference / "verify" / "inspire" / f"{oid}.npz")).arrays["success"]
        e = gs.arrays["energy"]
        best = int(np.argmin(np.where(ok, e, np.inf))) if ok.any() else int(np.argmin(e))  # verified first, then energy
        stage = open_stage(str(reference / "scenes" / "inspire" / f"{oid}.usda"))
        assert get_attr(stage.GetPrimAtPath("/World"), "cordex:graspIndex") == best, oid
        assert gs.object_ids == [oid] and len(gs) == 2
    page = open(reference / "views" / "inspire.html").read()
    assert all(oid in page for oid in man["objects"])  # one page, every object (one at a time)


def test_process_executor_gives_the_local_bytes(reference, tmp_path, device, on_cpu):
    run = tmp_path / "run"
    s = json.loads(cordex("run", "--out", run, *ARGS, "--device", device, "--executor", "processes", "--workers", "2",
                          "--json").stdout)
    assert all(v["ran"] == v["shards"] for v in s["stages"].values())
    ref, got = artefacts(reference), artefacts(run)
    assert sorted(ref) == sorted(got)
    if on_cpu:
        assert [f for f in ref if ref[f] != got[f]] == []
    r = cordex("run", "--out", tmp_path / "x", "--workers", "2", check=False)
    assert r.returncode == 2 and "only with --executor processes" in r.stderr


def test_verify_stage_batches_span_objects(reference):
    """The verify stage packs whole objects into batches of ``verify.batch`` grasps, one shard each, every
    object with its own results file: here the first two objects in one batch, the third in the next."""
    from cordex_warp.verify import VerifyResults

    man = json.load(open(reference / "run.json"))
    shards = man["stages"]["verify"]["shards"]
    assert sorted(shards) == ["inspire/00000", "inspire/00001"]
    assert sorted(shards["inspire/00000"]["outputs"]) == ["verify/inspire/drill_s0_0000.npz", "verify/inspire/hammer_s0_0000.npz"]
    assert sorted(shards["inspire/00000"]["summary"]["objects"]) == ["drill_s0_0000", "hammer_s0_0000"]
    for oid in man["objects"]:
        res = VerifyResults.load(str(reference / "verify" / "inspire" / f"{oid}.npz"))
        assert [o["id"] for o in res.meta["objects"]] == [oid] and len(res) == 2


def test_a_run_without_scenes_writes_none_and_needs_no_viewer(tmp_path, device):
    """``--no-scenes`` (headless machines, benchmarks): the run verifies its grasps and writes no scene or viewer
    page; run again without it, it writes them from the kept verdicts and redoes nothing else."""
    args = ["--category", "drill", *SETTINGS]
    run = tmp_path / "run"
    s = json.loads(cordex("run", "--out", run, *args, "--no-scenes", "--no-render", "--device", device, "--json",
                          without=("meshcat",)).stdout)
    assert "scenes" not in s["stages"] and not (run / "scenes").exists()
    assert [(a["hand"], a["verify"]["grasps"], "view" in a) for a in s["adapt"]] == [("inspire", 2, False)]
    s = json.loads(cordex("run", "--out", run, *args, "--no-render", "--device", device, "--json").stdout)
    assert {k for k, v in s["stages"].items() if v["ran"]} == {"scenes"}
    assert (run / "scenes" / "inspire").is_dir() and "view" in s["adapt"][0]


def test_a_ctrl_c_that_native_code_swallows_still_stops_the_job_after_its_shard(tmp_path):
    """A KeyboardInterrupt raised inside a ctypes callback (rtree's, in trimesh's queries) is printed and dropped
    there; the job stops at the end of that shard, with the shard's work recorded, instead of running on."""
    import ctypes

    from cordex_warp import jobs
    from cordex_warp.jobs import Ledger, Shard, StageJob, run_stage

    calls = []

    @ctypes.CFUNCTYPE(None)
    def native_callback():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler runs here, inside the callback

    def fn(ctx, shard, settings):
        calls.append(shard.key)
        if shard.key == "s0":
            native_callback()  # through ctypes' trampoline: the KeyboardInterrupt stays inside
        open(ctx.path(shard.outputs[0]), "w").write(shard.key)
        return {}

    job = StageJob(name="t", settings={}, fn=fn,
                   shards=tuple(Shard(key=f"s{i}", args={"i": i}, outputs=(f"o{i}.txt",)) for i in range(3)))
    led = Ledger.read(str(tmp_path), "m.json", "test", 1, "test")
    old = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        jobs.catch_interrupts()
        with pytest.raises(KeyboardInterrupt), led.lock():
            run_stage(led, job)
    finally:
        signal.signal(signal.SIGINT, old)
        jobs._INTERRUPTED[0] = False
    assert calls == ["s0"] and list(led.shard_records("t")) == ["s0"]
    # once the interrupt has been raised and handled, the process's next job runs to its end
    calls.clear()
    with led.lock():
        run_stage(led, StageJob(name="u", settings={}, fn=lambda ctx, shard, settings: open(ctx.path(shard.outputs[0]), "w").write("x") and {},
                                shards=tuple(Shard(key=f"u{i}", args={"i": i}, outputs=(f"u{i}.txt",)) for i in range(2))))
    assert sorted(led.shard_records("u")) == ["u0", "u1"]
