"""The cordex command: help, JSON summaries, determinism, errors and exit codes."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from cordex_warp.cli import main


def run(*args, ok=True):
    r = CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)
    if ok:
        assert r.exit_code == 0, r.output
    return r


def run_json(*args):
    return json.loads(run(*args, "--json").stdout)


@pytest.mark.parametrize("cmd", [[], ["run"], ["hands"], ["hands", "show"], ["hands", "export"], ["objects"],
                                 ["objects", "generate"], ["objects", "import"], ["objects", "categories"], ["objects", "show"], ["verify"]])
def test_every_command_has_help(cmd):
    out = run(*cmd, "--help").output
    assert "Usage:" in out and len(out) > 100


def test_hands_list_show_export(tmp_path):
    assert {h["name"] for h in run_json("hands", "list")["hands"]} == {"shadow", "inspire"}
    s = run_json("hands", "show", "inspire")
    assert s["dof"] == 6 and len(s["joints"]) == 12 and set(s["fingertips"]) == {"thumb", "index", "middle", "ring", "little"}
    assert sum(j["mimic"] is not None for j in s["joints"]) == 6
    assert "mimic" in run("hands", "show", "inspire").output
    out = tmp_path / "shadow.urdf"
    r = run_json("hands", "export", "shadow", "--format", "urdf", "--out", out)
    assert str(out) in r["written"] and os.path.exists(tmp_path / "shadow.cordex.json")
    # the exported file with its annotation file loads back as the same hand
    assert run_json("hands", "show", out)["dof"] == 22


def test_objects_generate_is_deterministic_and_resumable(tmp_path):
    a = run_json("objects", "generate", "--category", "hammer", "--count", 2, "--seed", 11, "--out", tmp_path / "a")
    assert a["written"] == 2 and a["kept"] == 0
    b = run_json("objects", "generate", "--category", "hammer", "--count", 2, "--seed", 11, "--out", tmp_path / "b")
    for f in os.listdir(tmp_path / "a"):
        if f.endswith(".usda"):
            assert open(tmp_path / "a" / f, "rb").read() == open(tmp_path / "b" / f, "rb").read()
    again = run_json("objects", "generate", "--category", "hammer", "--count", 2, "--seed", 11, "--out", tmp_path / "a")
    assert again["kept"] == 2 and again["written"] == 0
    assert b["objects"][0]["name"] == "hammer_s11_0000"
    shown = run_json("objects", "show", tmp_path / "a" / "hammer_s11_0001.usda")
    assert "functional_grip" in shown["regions"] and shown["designated_fingers"] == ["thumb", "index", "middle"]
    cats = run_json("objects", "categories")["categories"]
    assert len(cats) == 9 and "trigger_height" in cats["drill"]["parameters"]


def test_objects_import_cli(tmp_path):
    import trimesh

    from cordex_warp.objects import generate_object

    a = generate_object("pipette", 0, 0)
    src = tmp_path / "pip.stl"
    trimesh.Trimesh(a.vertices * 100, a.faces).export(src)  # centimetres
    top = a.vertices[:, 2].max() * 100
    out = tmp_path / "pip.usda"
    r = run_json("objects", "import", src, "--category", "pipette", "--functional", f"button=plane:0,0,1,{top - 0.5}",
                 "--avoid", f"tip=plane:0,0,-1,{-a.vertices[:, 2].min() * 100 - 1}", "--units", "cm", "--collision", "hull", "--out", out)
    assert r["out"] == str(out) and set(r["regions"]) == {"functional_button", "avoid_tip"}
    assert os.path.exists(out)


@pytest.mark.parametrize("args,needle", [
    (["objects", "generate", "--category", "toaster", "--out", "X"], "category 'toaster'"),
    (["hands", "show", "robotiq"], "robotiq"),
    (["objects", "show", "missing.usda"], "missing.usda"),
    (["objects", "import", "missing.obj", "--category", "drill", "--functional", "plane:0,0,1,0", "--out", "o.usda"], "missing.obj"),
    (["hands", "export", "shadow", "--format", "usd", "--out", "x.txt"], "x.txt"),
])
def test_errors_exit_nonzero_and_name_the_input(tmp_path, args, needle):
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        r = CliRunner().invoke(main, args)
    finally:
        os.chdir(cwd)
    assert r.exit_code == 2, r.output
    assert needle in r.stderr and r.stderr.startswith("error:")
    assert not [f for f in os.listdir(tmp_path) if f.endswith((".usda", ".usd"))]  # no partial output


def test_main_job_on_builtin_default(tmp_path):
    args = ["--count", 1, "--category", "drill", "--category", "syringe", "--grasps", 2, "--iterations", 5, "--views", 2,
            "--set", "verify.close_steps=10", "--set", "verify.push_steps=10"]
    s = run_json("run", "--out", tmp_path / "out", *args)
    assert s["objects"]["written"] == 2 and {h["name"] for h in s["hands"]} == {"shadow", "inspire"}
    assert s["newton"]["loaded"] == 4
    assert [a["grasps"] for a in s["adapt"]] == [4, 4] and all(os.path.exists(a["view"]) for a in s["adapt"])
    assert all(a["scenes"] == 2 and a["verify"]["grasps"] == 4 for a in s["adapt"]) and s["render"]["views"] == 4
    again = run_json("run", "--out", tmp_path / "out", *args)
    assert again["objects"]["kept"] == 2 and all(st["ran"] == 0 for st in again["stages"].values())
    assert again["adapt"] == s["adapt"]
    st = run_json("status", tmp_path / "out")
    assert [x["stage"] for x in st["stages"]] == ["hands", "objects", "check", "split", "demos", "contacts", "adapt", "verify",
                                                   "scenes", "render"]
    assert all(x["status"] == "done" and x["shards_done"] == x["shards_total"] for x in st["stages"])
    # other settings are refused, --from redoes a stage and what depends on it
    r = run("run", "--out", tmp_path / "out", *args, "--iterations", 6, ok=False)
    assert r.exit_code == 2 and "adapt.iterations" in r.stderr and "--from" in r.stderr
    redo = run_json("run", "--out", tmp_path / "out", *args[:-6], "--iterations", 6, "--views", 2, *args[-4:], "--from", "adapt")
    assert {k for k, v in redo["stages"].items() if v["ran"]} == {"adapt", "verify", "scenes"}


def test_the_readme_main_job_runs_at_its_defaults(tmp_path):
    """The README's first command, exactly as written there (its own options and defaults), in a
    fresh process: the contract with a new user. (A reduced run, as above, missed a stop at adapt
    that only the default objects hit.)"""
    import re
    import shlex

    with open(os.path.join(os.path.dirname(__file__), "..", "README.md")) as f:
        readme = f.read()
    m = re.search(r"\.venv/bin/cordex (run [^\n`]*)", readme)
    assert m, "the README's main command (.venv/bin/cordex run ...) is not there"
    args = shlex.split(m.group(1))
    assert args[:3] == ["run", "--out", "cordex_out"], args
    out = tmp_path / "cordex_out"
    r = subprocess.run([sys.executable, "-m", "cordex_warp.cli", *args[:2], str(out), *args[3:], "--json"], capture_output=True,
                       text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["objects"]["written"] == 18 and {h["name"] for h in s["hands"]} == {"shadow", "inspire"}
    for a in s["adapt"]:
        assert a["grasps"] == 72 and a["verify"]["grasps"] == 72 and a["scenes"] == 18 and os.path.exists(a["view"])
    assert s["render"]["views"] > 0
    st = json.loads(subprocess.run([sys.executable, "-m", "cordex_warp.cli", "status", str(out), "--json"], capture_output=True,
                                   text=True, check=True).stdout)
    assert all(x["status"] == "done" and x["shards_done"] == x["shards_total"] for x in st["stages"])


def test_json_on_stdout_stays_clean_of_native_prints():
    """Native code writing to descriptor 1 (MuJoCo Warp's kernels printf "solver iterations limit reached", which
    once came before the main job's --json document) goes to stderr: stdout carries the command's JSON alone."""
    code = ("import os, cordex_warp.hands as H\n"
            "f = H.load_hand\n"
            "H.load_hand = lambda *a, **k: (os.write(1, b'solver iterations limit reached\\n'), f(*a, **k))[1]\n"
            "from cordex_warp.cli import main\n"
            "main(['hands', 'show', 'shadow', '--json'])\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["dof"] == 22
    assert "solver iterations limit reached" in r.stderr


def test_console_script_entry_point():
    r = subprocess.run([sys.executable, "-m", "cordex_warp.cli", "hands", "show", "shadow", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["dof"] == 22
    r = subprocess.run([sys.executable, "-m", "cordex_warp.cli", "objects", "generate", "--category", "nope", "--out", "x"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "nope" in r.stderr
    np.testing.assert_equal(r.stdout, "")


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_view_ends_its_meshcat_server_on_sigterm_and_sigint(tmp_path, sig):
    import signal
    import time

    import psutil

    from cordex_warp.objects import generate_object
    from cordex_warp.scenes.object_usd import write_object_usd

    obj = str(tmp_path / "drill.usda")
    write_object_usd(generate_object("drill", 0, 0), obj)
    p = subprocess.Popen([sys.executable, "-m", "cordex_warp.cli", "view", obj], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    line = p.stdout.readline()  # "meshcat viewer at http://127.0.0.1:PORT/static/ (Ctrl-C to quit)"
    assert "meshcat viewer at http://127.0.0.1:" in line, p.stderr.read()
    servers = [c for c in psutil.Process(p.pid).children(recursive=True) if "meshcat_server" in " ".join(c.cmdline())]
    assert servers
    p.send_signal(getattr(signal, sig))
    assert p.wait(timeout=30) in (0, -getattr(signal, sig))

    def alive(s):
        try:
            return s.is_running() and s.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return False

    t0 = time.time()
    while any(alive(s) for s in servers) and time.time() - t0 < 10:
        time.sleep(0.1)
    assert not any(alive(s) for s in servers)
