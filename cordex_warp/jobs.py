"""The job runner: every stage's work cut into shards, executed locally or as Ray tasks, recorded.

A :class:`StageJob` is a stage's settings, its shards and one module-level shard function. A
:class:`Shard` names the files it reads and writes (paths relative to the job's root folder) and
its arguments; the shard function computes it from those files alone, through a
:class:`ShardContext` that maps each path to where it lives on the machine running it. The
:class:`Ledger` of the root keeps what was done: a JSON manifest (one record per stage: settings,
their hash, status, timings, the package version, and once the stage is finished every shard's
record) and, while a stage runs, an append-only journal with one line per finished shard (the
hashes of its inputs and outputs, its summary, seconds, device).

:func:`run_stage` reuses a recorded shard when its arguments and the hashes of its inputs are
unchanged and its outputs are intact; it redoes one whose inputs changed or whose outputs are gone;
it refuses a stage run with other settings (``restart`` to redo it) and outputs changed behind its
back (an error naming the file: nothing is silently trusted or overwritten). Every output is
written atomically and recorded only once whole, so ``kill -9`` at any
moment and a re-run give the bytes of an uninterrupted run. One process works in a root at a time
(:class:`RootLock`).

Executors: :class:`LocalExecutor` (in this process, the default), :class:`ProcessExecutor`
(worker processes of this machine, one per core; a shard that uses a whole GPU runs one per GPU
at a time, lighter ones share it) and :class:`RayExecutor` (each shard a Ray task: the task
gets its input files as bytes, writes into a private temporary tree that mirrors the root's
paths, and returns its outputs as bytes, which this process writes and records; so the same
shards give the same bytes, the cluster needs no shared file system, and a task whose worker dies is retried without anything lost or recorded twice).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import sys
import time
from typing import Callable, Iterator

from . import __version__
from .config import Choice, settings_hash
from .errors import CordexError, check_format
from .npz_io import is_temp_name, sha256_file, write_bytes_atomic, write_json_atomic


class Status(Choice):
    PENDING = "pending"
    RUNNING = "running"
    DONE = "done"


class ExecutorKind(Choice):
    LOCAL = "local"
    PROCESSES = "processes"
    RAY = "ray"


# ----------------------------------------------------------------------------------- shards
@dataclasses.dataclass(frozen=True, kw_only=True)
class Shard:
    """One unit of a stage's work. Paths are relative to the job's root."""

    key: str  # stable, unique within the stage (e.g. "inspire/drill/0000")
    args: dict  # JSON-able arguments of the shard function
    inputs: tuple = ()  # files it reads
    outputs: tuple = ()  # files it writes (all of them, every time)
    size: int = 1  # work items, for progress (objects, grasps, views)
    gpu: float = 0.0  # share of a GPU it uses (Ray requests it where the cluster has GPUs): 1 for big batches, less to share one

    @property
    def args_hash(self) -> str:
        return settings_hash(self.args)


@dataclasses.dataclass(frozen=True, kw_only=True)
class StageJob:
    name: str  # e.g. "adapt"
    settings: dict  # JSON-able; a change is refused unless the stage is redone
    shards: tuple
    fn: Callable  # fn(ctx: ShardContext, shard: Shard, settings: dict) -> dict (JSON-able summary)
    unit: str = "items"
    # the settings at their defaults, in the same shape: a setting recorded on one side only (a run made by
    # an older version, before the setting existed) counts as unchanged where it is at its default
    defaults: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        keys = [s.key for s in self.shards]
        if len(set(keys)) != len(keys):
            dup = sorted({k for k in keys if keys.count(k) > 1})[0]
            raise CordexError(f"stage {self.name}", f"two shards of the same work ('{dup}'): an input given twice?")
        outs = [o for s in self.shards for o in s.outputs]
        if len(set(outs)) != len(outs):
            dup = sorted({o for o in outs if outs.count(o) > 1})[0]
            raise CordexError(f"stage {self.name}", f"two shards would write {dup}")


class ShardContext:
    """Where a shard's files are: ``path(rel)`` is the file ``rel`` of the root on this machine.

    Locally that is the root itself; in a Ray task a private temporary tree that mirrors the root's
    absolute paths, so paths relative between files (a grasp set naming its object) come out the same."""

    def __init__(self, root: str, device: str | None = None, prefix: str = ""):
        self.root = os.path.abspath(root)
        self.prefix = prefix
        self.device = device

    def path(self, rel: str) -> str:
        return os.path.normpath(self.prefix + os.path.join(self.root, rel)) if self.prefix else \
            os.path.normpath(os.path.join(self.root, rel))


# ----------------------------------------------------------------------------------- lock
class RootLock:
    """An exclusive lock on a job root (``fcntl.flock`` on a lock file): a second process refuses."""

    def __init__(self, path: str, subject: str, on_acquire=None):
        self.path, self.subject, self._fd, self.on_acquire = path, subject, None, on_acquire

    def __enter__(self):
        import fcntl

        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                pid = os.read(fd, 32).decode().strip() or "?"
            except OSError:
                pid = "?"
            os.close(fd)
            raise CordexError(self.subject, f"in use by another cordex process (pid {pid}); wait for it to finish") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        if self.on_acquire is not None:
            try:
                self.on_acquire()
            except BaseException:
                self.__exit__()
                raise
        return self

    def __exit__(self, *exc):
        import fcntl

        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


# ----------------------------------------------------------------------------------- file hashes
class FileHashes:
    """SHA-256 of files, cached per (path, size, mtime) within a process."""

    def __init__(self):
        self._cache: dict = {}

    def stat(self, path: str):
        try:
            st = os.stat(path)
        except OSError:
            return None
        return st.st_size, st.st_mtime_ns

    def sha(self, path: str) -> str | None:
        st = self.stat(path)
        if st is None:
            return None
        key = (os.path.abspath(path), *st)
        if key not in self._cache:
            self._cache[key] = sha256_file(path)
        return self._cache[key]

    def record(self, path: str) -> dict:
        size, mtime = self.stat(path)
        return {"sha256": self.sha(path), "size": size, "mtime_ns": mtime}

    def intact(self, path: str, rec: dict) -> bool:
        """True if ``path`` holds what ``rec`` recorded (a changed size or time is re-hashed)."""
        st = self.stat(path)
        if st is None:
            return False
        if st == (rec.get("size"), rec.get("mtime_ns")):
            return True
        return st[0] == rec.get("size") and self.sha(path) == rec.get("sha256")


HASHES = FileHashes()


# ----------------------------------------------------------------------------------- ledger
class Ledger:
    """The manifest (JSON) of a job root and the journals of its running stages.

    ``data["stages"][name]`` is a stage record; its finished shards are ``shards`` in the record
    plus the lines of ``journal/<name>.jsonl`` (written while the stage runs, folded into the
    manifest when it finishes)."""

    def __init__(self, root: str, manifest: str, fmt: str, version: int, what: str, data: dict | None = None):
        self.root = os.path.abspath(root)
        self.manifest_path = os.path.join(self.root, manifest)
        self.fmt, self.version, self.what = fmt, version, what
        self.data = data if data is not None else {"format": fmt, "version": version, "stages": {}}

    @classmethod
    def read(cls, root: str, manifest: str, fmt: str, version: int, what: str) -> "Ledger":
        """The ledger at ``root`` (a new one if there is no manifest); bad manifests are refused."""
        led = cls(root, manifest, fmt, version, what)
        if os.path.exists(led.manifest_path):
            led.data = read_manifest(led.manifest_path, fmt, version, what)
            led.data.setdefault("stages", {})
        return led

    def lock(self) -> "RootLock":
        """The root's lock; the manifest is read again once it is held (another process may have
        finished a stage since this ledger was read)."""
        return RootLock(os.path.join(self.root, ".lock"), self.root, on_acquire=self.reload)

    def reload(self):
        if os.path.exists(self.manifest_path):
            self.data = read_manifest(self.manifest_path, self.fmt, self.version, self.what)
            self.data.setdefault("stages", {})

    def save(self):
        write_json_atomic(self.manifest_path, self.data)

    def journal_path(self, stage: str) -> str:
        return os.path.join(self.root, "journal", stage.replace("/", "_") + ".jsonl")

    def stage(self, name: str) -> dict | None:
        return self.data["stages"].get(name)

    def shard_records(self, name: str) -> dict:
        rec = self.stage(name) or {}
        out = dict(rec.get("shards") or {})
        path = self.journal_path(name)
        if os.path.exists(path):
            with open(path, "rb") as f:
                for line in f.read().split(b"\n"):
                    try:
                        r = json.loads(line)
                    except (json.JSONDecodeError, UnicodeDecodeError):
                        continue  # a torn last line (killed while writing): that shard is redone
                    if isinstance(r, dict) and "key" in r:
                        out[r["key"]] = r
        return out

    def append(self, name: str, record: dict):
        path = self.journal_path(name)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "ab") as f:
            end = f.tell()
            if end > 0:  # cut a torn last line left by a killed run
                with open(path, "rb") as r:
                    r.seek(end - 1)
                    torn = r.read(1) != b"\n"
                    if torn:
                        r.seek(0)
                        data = r.read()
                if torn:
                    f.truncate(data.rfind(b"\n") + 1)
            f.write((json.dumps(record, separators=(",", ":")) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())

    def forget(self, name: str):
        """Drop a stage's record and journal (its outputs are the caller's to remove)."""
        self.data["stages"].pop(name, None)
        path = self.journal_path(name)
        if os.path.exists(path):
            os.remove(path)


@contextlib.contextmanager
def removed_if_nothing_done(ledger: "Ledger"):
    """A job root that this call creates is removed again if the call fails before any shard of
    any stage is recorded (nothing to resume: a failed command leaves nothing behind)."""
    existed = os.path.exists(ledger.root)
    try:
        yield
    except BaseException:
        if not existed and not any(ledger.shard_records(name) for name in ledger.data["stages"]):
            shutil.rmtree(ledger.root, ignore_errors=True)
        raise


def read_manifest(path: str, fmt: str, version: int, what: str, mappings: tuple[str, ...] = ("objects", "hands", "settings")) -> dict:
    """Read a job manifest, refusing one whose format, version, stage records or named ``mappings`` are off."""
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise CordexError(path, f"the {what} manifest does not parse ({e.msg} at line {e.lineno}); restore it from a "
                                f"copy, or start again in another folder") from None
    except OSError as e:
        raise CordexError(path, f"cannot read the {what} manifest ({e.strerror})") from None
    check_format(path, data, fmt, version, f"{what} manifest")
    stages = data.get("stages", {})
    if not isinstance(stages, dict) or not all(isinstance(r, dict) for r in stages.values()):
        raise CordexError(path, f"the {what} manifest's 'stages' is not a mapping of stage records")
    for key in mappings:
        if key in data and not isinstance(data[key], dict):
            raise CordexError(path, f"the {what} manifest's '{key}' is not a mapping")
    return data


# ----------------------------------------------------------------------------------- executors
def _run_here(job: StageJob, shard: Shard, ctx: ShardContext) -> dict:
    t = time.perf_counter()
    summary = job.fn(ctx, shard, job.settings) or {}
    return {"summary": summary, "files": None, "seconds": time.perf_counter() - t, "device": str(ctx.device or "")}


class LocalExecutor:
    """Shards one after the other in this process."""

    kind = ExecutorKind.LOCAL

    def run(self, job: StageJob, shards: list, root: str, device) -> Iterator[tuple]:
        for s in shards:
            yield s, _run_here(job, s, ShardContext(root, device))


def _process_shard(fn, shard: Shard, settings: dict, root: str, device, stage: str) -> dict:
    """A worker process's shard: like the local executor's, in another process."""
    job = StageJob(name=stage, settings=settings, shards=(shard,), fn=fn)
    return _run_here(job, shard, ShardContext(root, device))


class ProcessExecutor:
    """Shards in parallel worker processes of this machine (``workers``, default: one per core);
    they write their outputs in place, this process records them. Shards that use a whole GPU run
    one per GPU at a time; lighter ones (transfer) share it."""

    kind = ExecutorKind.PROCESSES

    def __init__(self, workers: int | None = None):
        self.workers = max(1, int(workers or os.cpu_count() or 1))

    def run(self, job: StageJob, shards: list, root: str, device) -> Iterator[tuple]:
        import multiprocessing
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        gpus = []
        if device is None or str(device) == "cuda":
            import warp as wp

            gpus = [str(d) for d in wp.get_cuda_devices()] if wp.is_cuda_available() else []
        elif str(device).startswith("cuda"):
            gpus = [str(device)]  # the one GPU the user named
        load = {g: 0.0 for g in gpus}
        todo, running = list(shards), {}
        with ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            while todo or running:
                while todo and len(running) < self.workers:
                    s = todo[0]
                    dev = device
                    if gpus and s.gpu > 0:  # the least loaded GPU, if this shard's share still fits on it
                        g = min(gpus, key=lambda k: load[k])
                        if load[g] > 0 and load[g] + s.gpu > 1 + 1e-9:
                            break  # every GPU is full: wait for a shard to finish
                        dev, load[g] = g, load[g] + s.gpu
                    todo.pop(0)
                    running[pool.submit(_process_shard, job.fn, s, job.settings, root, dev, job.name)] = (s, dev)
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for f in done:
                    s, dev = running.pop(f)
                    if dev in load:
                        load[dev] -= s.gpu
                    yield s, f.result()


def _ray_shard(fn, shard: Shard, settings: dict, root: str, inputs: dict, device, stage: str) -> dict:
    """A Ray task: materialise the inputs in a private tree mirroring the root, run, return the outputs."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="cordex-shard-") as tmp:
        ctx = ShardContext(root, device, prefix=tmp)
        for rel, data in inputs.items():
            p = ctx.path(rel)
            os.makedirs(os.path.dirname(p), exist_ok=True)
            with open(p, "wb") as f:
                f.write(data)
        job = StageJob(name=stage, settings=settings, shards=(shard,), fn=fn)
        res = _run_here(job, shard, ctx)
        files = {}
        for rel in shard.outputs:
            p = ctx.path(rel)
            if not os.path.isfile(p):
                raise RuntimeError(f"shard {shard.key} of stage {stage} did not write {rel}")
            with open(p, "rb") as f:
                files[rel] = f.read()
        res["files"] = files
        res["node"] = os.uname().nodename
        return res


class RayExecutor:
    """Shards as Ray tasks on a cluster (``address``: ``HOST:PORT`` of its head, or ``auto``; None
    starts a local one). GPU shards request one GPU per task where the cluster has GPUs."""

    kind = ExecutorKind.RAY

    def __init__(self, address: str | None = None, device: str | None = None, max_retries: int = 3):
        self.address, self.device, self.max_retries = address, device, max_retries
        try:
            import ray  # noqa: F401
        except ImportError:
            raise CordexError("--executor ray", "Ray is not installed: pip install 'cordex-warp[ray]'") from None
        if address and address != "auto":
            _reachable(address)  # before any work: ray.init would wait for an address that never answers

    def _init(self):
        import ray

        if not ray.is_initialized():
            try:
                ray.init(address=self.address, include_dashboard=False, log_to_driver=False,
                         configure_logging=False, logging_level="ERROR")
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise CordexError(f"--address {self.address}", f"cannot reach a Ray cluster ({str(e).splitlines()[0][:160]})") from None
        return ray

    def run(self, job: StageJob, shards: list, root: str, device) -> Iterator[tuple]:
        ray = self._init()
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        gpus = any(n["Resources"].get("GPU", 0) >= 1 and n["Resources"].get("CPU", 0) >= 1 for n in nodes)
        cpus = max(1, int(sum(n["Resources"].get("CPU", 0) for n in nodes)))
        if not any(n["Resources"].get("CPU", 0) >= 1 for n in nodes):
            raise CordexError(f"--address {self.address}", "the Ray cluster has no node with a CPU to run tasks on")
        task = ray.remote(_ray_shard)
        limit = 2 * cpus
        todo = list(shards)
        running: dict = {}
        while todo or running:
            while todo and len(running) < limit:
                s = todo.pop(0)
                want_gpu = s.gpu > 0 and gpus
                # a device the user named, else each worker's own choice (the driver may have no GPU)
                dev = self.device
                if s.gpu > 0 and not want_gpu:
                    dev = "cpu"
                inputs = {}
                for rel in s.inputs:
                    with open(os.path.join(root, rel), "rb") as f:
                        inputs[rel] = f.read()
                ref = task.options(num_cpus=1, num_gpus=float(s.gpu) if want_gpu else 0, max_retries=self.max_retries,
                                   name=f"cordex:{job.name}").remote(job.fn, s, job.settings, root, inputs, dev, job.name)
                running[ref] = s
            ready, _ = ray.wait(list(running), num_returns=1)
            ref = ready[0]
            s = running.pop(ref)
            try:
                out = ray.get(ref)
            except ray.exceptions.RayError as e:  # a task's own error, or its worker or objects lost past the retries
                cause = e.cause if getattr(e, "cause", None) is not None else e
                if isinstance(cause, CordexError):
                    raise cause from None
                lines = [ln for ln in str(cause).splitlines() if ln.strip()] or [type(cause).__name__]
                raise CordexError(f"stage {job.name} shard {s.key}", f"failed on the Ray cluster: {lines[-1][:300]}") from None
            yield s, out


def _reachable(address: str, timeout: float = 5.0):
    """Refuse a HOST:PORT that accepts no connection (``ray.init`` would wait for it for ever)."""
    import socket

    host, _, port = address.rpartition(":")
    try:
        port_n = int(port)
    except ValueError:
        raise CordexError(f"--address {address}", "expected HOST:PORT of the Ray head (or 'auto')") from None
    try:
        socket.create_connection((host or "127.0.0.1", port_n), timeout=timeout).close()
    except OSError as e:
        raise CordexError(f"--address {address}", f"no Ray cluster answers there ({e.strerror or e})") from None


def make_executor(kind, address: str | None = None, workers: int | None = None, device: str | None = None):
    """The executor of ``--executor`` (``device``: the one the user named, for Ray's workers)."""
    kind = ExecutorKind(kind)
    if workers and kind is not ExecutorKind.PROCESSES:
        raise CordexError(f"--workers {workers}", "only with --executor processes")
    if kind is ExecutorKind.RAY:
        return RayExecutor(address, device)
    if address:
        raise CordexError(f"--address {address}", "only with --executor ray")
    if kind is ExecutorKind.PROCESSES:
        return ProcessExecutor(workers)
    return LocalExecutor()


# ----------------------------------------------------------------------------------- progress
class NoProgress:
    def update(self, n=1):
        pass

    def close(self):
        pass


def tqdm_progress(desc: str, total: int, unit: str, initial: int = 0):
    """One progress bar on stderr (count, rate, ETA)."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=f" {unit}", file=sys.stderr, dynamic_ncols=True,
                leave=True, smoothing=0.1, mininterval=0.5)


# ----------------------------------------------------------------------------------- running a stage
@dataclasses.dataclass
class StageResult:
    name: str
    summaries: dict  # shard key -> summary (every shard, reused or run)
    ran: int
    reused: int
    redone: int  # of ``ran``: shards whose inputs or arguments had changed
    seconds: float  # this process's time in the shards it ran
    items_run: int
    ran_keys: list = dataclasses.field(default_factory=list)  # the shards run by this call

    @property
    def rate(self) -> float | None:
        return round(self.items_run / self.seconds, 2) if self.seconds > 0 and self.items_run else None


def clean_temp_files(folder: str):
    """Remove temporary files that a killed writer left in ``folder`` (the caller holds the root's lock)."""
    if os.path.isdir(folder):
        for name in os.listdir(folder):
            if is_temp_name(name):
                try:
                    os.remove(os.path.join(folder, name))
                except OSError:
                    pass


def check_settings(ledger: Ledger, job: StageJob, redo_hint: str):
    rec = ledger.stage(job.name)
    if rec is None or rec.get("settings_hash") == settings_hash(job.settings):
        return
    diff = settings_differences(rec.get("settings") or {}, job.settings, job.defaults)
    if not diff and rec.get("settings") is not None:
        return
    raise CordexError(ledger.root, f"stage '{job.name}' was run here with other settings ({', '.join(diff) or 'changed'}); "
                                   f"{redo_hint}")


def settings_differences(old: dict, new: dict, defaults: dict | None = None) -> list[str]:
    """The dotted names of the settings that differ between two settings dicts. A setting only one side
    records (one added, or one a run made by an older version did not have yet) differs unless its value
    there is its value in ``defaults``: a new setting at its default leaves the work as it was."""
    old, new, base = _flat(old), _flat(new), _flat(defaults or {})
    missing = object()

    def differs(k) -> bool:
        a, b = old.get(k, missing), new.get(k, missing)
        if a is not missing and b is not missing:
            return a != b
        present = b if a is missing else a
        return k not in base or base[k] != present

    return sorted(k for k in set(old) | set(new) if differs(k))


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def run_stage(ledger: Ledger, job: StageJob, executor=None, device=None, progress=None,
              redo_hint: str = "rerun with --restart to redo it", subset_ok: bool = True) -> StageResult:
    """Run ``job``'s shards that are not done; record each as it finishes. The caller holds the lock.

    ``subset_ok``: shards recorded earlier that this job no longer has stay recorded (a folder that
    collects work of several calls); otherwise such a job is refused as one with other settings."""
    executor = executor or LocalExecutor()
    hint_for = redo_hint.replace
    redo_hint = hint_for("{stage}", job.name)
    check_settings(ledger, job, redo_hint)
    records = ledger.shard_records(job.name)
    keys = {s.key for s in job.shards}
    if not subset_ok:
        gone = sorted(set(records) - keys)
        if gone:
            raise CordexError(ledger.root, f"stage '{job.name}' was run here on more ({len(gone)} shards this run does not have, "
                                           f"e.g. {gone[0]}); {redo_hint}")
    pending, summaries, redone = [], {}, 0
    for s in job.shards:
        r = records.get(s.key)
        outs = (r or {}).get("outputs") or {}
        present = all(os.path.exists(os.path.join(ledger.root, rel)) for rel in outs)
        if r is not None and r.get("args_hash") == s.args_hash and present and _inputs_unchanged(ledger.root, s, r):
            for rel, out in outs.items():
                if not HASHES.intact(os.path.join(ledger.root, rel), out):
                    raise CordexError(os.path.join(ledger.root, rel), f"changed since stage '{job.name}' wrote it (its SHA-256 "
                                                                       f"differs); restore it, or {redo_hint}")
            summaries[s.key] = r.get("summary", {})
            continue
        redone += r is not None
        pending.append(s)
    # the inputs as they are when the shards start (a file changed while a shard runs is not paired with its outputs)
    in_sha = {s.key: {rel: HASHES.sha(os.path.join(ledger.root, rel)) for rel in s.inputs} for s in pending}
    _check_upstream(ledger, job.name, in_sha, hint_for)  # before the record changes: a refusal leaves it as it was
    stage_rec = ledger.data["stages"].setdefault(job.name, {})
    if pending or stage_rec.get("status") != Status.DONE.value:
        stage_rec.update(status=Status.RUNNING.value, settings=job.settings, settings_hash=settings_hash(job.settings),
                         shards_total=len(job.shards), cordex_version=__version__, unit=job.unit,
                         items_total=int(sum(s.size for s in job.shards)))
        stage_rec.setdefault("started", _now())
        stage_rec.setdefault("seconds", 0.0)
        ledger.save()
    if not pending and stage_rec.get("status") == Status.DONE.value:  # nothing to do: the record stays as it is
        return StageResult(job.name, {s.key: summaries.get(s.key, {}) for s in job.shards}, 0, len(job.shards), 0, 0.0, 0, [])
    for folder in sorted({os.path.dirname(os.path.join(ledger.root, o)) for s in pending for o in s.outputs}):
        clean_temp_files(folder)
    bar = (progress if progress and pending else lambda *a, **k: NoProgress())(
        job.name, int(sum(s.size for s in job.shards)), job.unit, int(sum(s.size for s in job.shards if s.key in summaries)))
    t_run, items = 0.0, 0
    try:
        for s, res in executor.run(job, pending, ledger.root, device):
            if res.get("files") is not None:
                for rel, data in res["files"].items():
                    write_bytes_atomic(os.path.join(ledger.root, rel), data)
            outputs = {}
            for rel in s.outputs:
                p = os.path.join(ledger.root, rel)
                if not os.path.isfile(p):
                    raise CordexError(f"stage {job.name} shard {s.key}", f"did not write {rel}")
                outputs[rel] = HASHES.record(p)
            rec = {"key": s.key, "args_hash": s.args_hash, "inputs": in_sha[s.key],
                   "outputs": outputs, "summary": res.get("summary", {}), "seconds": round(res.get("seconds", 0.0), 4),
                   "device": res.get("device", ""), "finished": _now()}
            if res.get("node"):
                rec["node"] = res["node"]
            ledger.append(job.name, rec)
            summaries[s.key] = rec["summary"]
            t_run += res.get("seconds", 0.0)
            items += s.size
            bar.update(s.size)
            raise_if_interrupted()  # a Ctrl-C that native code swallowed during the shard: its work is kept
    except KeyboardInterrupt:
        _INTERRUPTED[0] = False  # handled by whoever catches it: a later job of the process runs
        raise
    finally:
        bar.close()
    stage_rec["shards"] = ledger.shard_records(job.name)
    stage_rec.update(status=Status.DONE.value, finished=_now(), seconds=round(stage_rec.get("seconds", 0.0) + t_run, 3),
                     shards_done=len(job.shards))
    ledger.save()
    jp = ledger.journal_path(job.name)
    if os.path.exists(jp):
        os.remove(jp)
    try:
        os.rmdir(os.path.dirname(jp))
    except OSError:
        pass  # other stages' journals are still there
    return StageResult(job.name, {s.key: summaries.get(s.key, {}) for s in job.shards}, len(pending),
                       len(job.shards) - len(pending), redone, t_run, items, [s.key for s in pending])


def _check_upstream(ledger: Ledger, name: str, in_sha: dict, hint_for):
    """Refuse inputs that another stage of this root wrote and that have changed since (an edit behind the
    run's back that kept the file's size and time passes that stage's own check, not this full hash)."""
    now = {rel: sha for shas in in_sha.values() for rel, sha in shas.items()}
    if not now:
        return
    for stage in ledger.data["stages"]:
        if stage == name:
            continue
        for rec in ledger.shard_records(stage).values():
            for rel, out in ((rec or {}).get("outputs") or {}).items():
                if now.get(rel) is not None and now[rel] != (out or {}).get("sha256"):
                    raise CordexError(os.path.join(ledger.root, rel), f"changed since stage '{stage}' wrote it (its SHA-256 "
                                                                       f"differs); restore it, or {hint_for('{stage}', stage)}")


def _inputs_unchanged(root: str, s: Shard, rec: dict) -> bool:
    recorded = rec.get("inputs") or {}
    if set(recorded) != set(s.inputs):
        return False
    return all(HASHES.sha(os.path.join(root, rel)) == sha for rel, sha in recorded.items())


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def stage_progress(ledger: Ledger, name: str) -> dict:
    """Progress of a stage from its record and journal: status, shards done / total, items, seconds."""
    rec = ledger.stage(name) or {}
    done = ledger.shard_records(name)
    return {"stage": name, "status": rec.get("status", Status.PENDING.value), "shards_done": len(done),
            "shards_total": rec.get("shards_total"), "items_total": rec.get("items_total"), "unit": rec.get("unit"),
            "seconds": round(rec.get("seconds", 0.0) + sum(r.get("seconds", 0.0) for k, r in done.items()
                                                            if k not in (rec.get("shards") or {})), 2),
            "settings_hash": (rec.get("settings_hash") or "")[:12], "cordex_version": rec.get("cordex_version"),
            "started": rec.get("started"), "finished": rec.get("finished")}


_INTERRUPTED = [False]


def _on_sigint(signum, frame):
    _INTERRUPTED[0] = True
    signal.default_int_handler(signum, frame)  # KeyboardInterrupt, as Python's own handler


def catch_interrupts():
    """Remember a Ctrl-C as well as raising it: a KeyboardInterrupt raised inside a native library's callback into
    Python (rtree's, through ctypes) is printed and dropped there, and the job would run on; :func:`run_stage` then
    stops after the shard it is in. Left alone where SIGINT is ignored (a background job of a shell)."""
    _INTERRUPTED[0] = False
    if signal.getsignal(signal.SIGINT) in (signal.default_int_handler, _on_sigint):
        signal.signal(signal.SIGINT, _on_sigint)


def raise_if_interrupted():
    if _INTERRUPTED[0]:
        raise KeyboardInterrupt


def ignore_sigpipe():  # pragma: no cover - CLI nicety
    if hasattr(signal, "SIGPIPE"):
        signal.signal(signal.SIGPIPE, signal.SIG_DFL)


__all__ = ["Shard", "StageJob", "ShardContext", "Ledger", "RootLock", "LocalExecutor", "ProcessExecutor", "RayExecutor",
           "make_executor",
           "run_stage", "StageResult", "Status", "ExecutorKind", "tqdm_progress", "stage_progress", "HASHES"]
