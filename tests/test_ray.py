"""The Ray executor on a real local cluster (a head and a worker node on 127.0.0.1, started here):
the same bytes as the local executor, and a worker killed mid-task loses and duplicates nothing."""

import json
import os
import signal
import time

import pytest

ray = pytest.importorskip("ray")

from test_rundir import ARGS, artefacts, cordex  # noqa: E402  (the small run of the run-directory tests)

from cordex_warp.jobs import make_executor  # noqa: E402

# no calls out: Ray's usage statistics off, and its start-up probes sent to a closed loopback port
QUIET = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_USAGE_STATS_REPORT_URL": "http://127.0.0.1:9/",
         **{k: "http://127.0.0.1:9" for k in ("http_proxy", "https_proxy", "HTTP_PROXY", "HTTPS_PROXY")},
         **{k: "localhost,127.0.0.1,::1" for k in ("no_proxy", "NO_PROXY")},
         "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # keep 127.0.0.1 (Ray would rewrite it to the machine's address)


@pytest.fixture(scope="module")
def cluster():
    import tempfile

    from ray.cluster_utils import Cluster

    mp = pytest.MonkeyPatch()
    for k, v in QUIET.items():
        mp.setenv(k, v)
    from ray._common.utils import get_default_ray_temp_dir

    tmp = tempfile.mkdtemp(prefix="rt", dir="/tmp")  # Ray's unix sockets need a short path
    # the head writes its address file into Ray's default temp folder even with temp_dir given (ray 2.x), and
    # fails on a fresh machine where that folder does not exist yet
    os.makedirs(get_default_ray_temp_dir(), exist_ok=True)
    node = {"num_cpus": 1, "object_store_memory": 80 * 1024 * 1024, "node_ip_address": "127.0.0.1"}
    c = Cluster(initialize_head=True, enable_token_auth=False, head_node_args={**node, "include_dashboard": False,
                                                                              "temp_dir": tmp})
    try:
        c.add_node(**node)
        c.wait_for_nodes()
        yield c
    finally:
        c.shutdown()
        mp.undo()
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory, device):
    root = tmp_path_factory.mktemp("local") / "run"
    cordex("run", "--out", root, *ARGS, "--device", device, "--json")
    return root


def test_ray_executor_gives_the_local_bytes(cluster, local_run, tmp_path, device, on_cpu):
    root = tmp_path / "run"
    s = json.loads(cordex("run", "--out", root, *ARGS, "--device", device, "--executor", "ray", "--address", cluster.address,
                          "--json").stdout)
    assert all(v["ran"] == v["shards"] for v in s["stages"].values())
    ref, got = artefacts(local_run), artefacts(root)
    assert sorted(ref) == sorted(got)
    if on_cpu:
        assert [f for f in ref if ref[f] != got[f]] == []
    man = json.load(open(root / "run.json"))
    nodes = {r.get("node") for st in man["stages"].values() for r in st["shards"].values()}
    assert nodes and None not in nodes  # every shard ran as a Ray task
    # the local executor resumes what Ray made
    again = json.loads(cordex("run", "--out", root, *ARGS, "--device", device, "--json").stdout)
    assert all(v["ran"] == 0 for v in again["stages"].values())


def _cordex_tasks():
    import psutil

    out = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info.get("cmdline") or []
        if cmd and cmd[0].startswith("ray::cordex:adapt"):
            out.append(p)
    return out


def test_a_worker_killed_mid_task_loses_nothing(cluster, local_run, tmp_path, device, on_cpu):
    import subprocess
    import sys

    root = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "cordex_warp.cli", "run", "--out", str(root), *ARGS, "--device", device,
                          "--executor", "ray", "--address", cluster.address, "--json"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    killed, t0 = [], time.time()
    while p.poll() is None and not killed and time.time() - t0 < 600:
        for proc in _cordex_tasks():
            try:
                os.kill(proc.pid, signal.SIGKILL)  # the worker dies mid-task: Ray retries the task elsewhere
                killed.append(proc.pid)
            except ProcessLookupError:
                pass
            break
        time.sleep(0.01)
    out, err = p.communicate(timeout=900)
    assert killed, "no adaptation task was seen running"
    assert p.returncode == 0, err[-3000:]
    s = json.loads(out)
    assert s["stages"]["adapt"]["ran"] == s["stages"]["adapt"]["shards"] == 3
    man = json.load(open(root / "run.json"))
    assert sorted(man["stages"]["adapt"]["shards"]) == ["inspire/00000", "inspire/00001", "inspire/00002"]
    ref, got = artefacts(local_run), artefacts(root)
    assert sorted(ref) == sorted(got)
    if on_cpu:
        assert [f for f in ref if ref[f] != got[f]] == []


def test_executor_choice_and_bad_addresses(tmp_path):
    from cordex_warp.errors import CordexError

    assert make_executor("local").kind == "local" and make_executor("ray").kind == "ray"
    with pytest.raises(CordexError, match="only with --executor ray"):
        make_executor("local", "127.0.0.1:6379")
    r = cordex("run", "--out", tmp_path / "run", "--executor", "ray", "--address", "127.0.0.1:1", check=False, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("error: --address 127.0.0.1:1") and "no Ray cluster" in r.stderr
    assert not os.path.exists(tmp_path / "run")
