"""The framework's files on disk: atomic, deterministic NumPy ``.npz`` and text writes, and hashes.

Every writer goes through a temporary name beside the target and a rename, so readers see the
whole file or nothing. ``.npz`` files are written with fixed zip timestamps (``np.savez`` stamps
the current time into each member), so the same arrays give the same bytes: a killed and resumed
job reproduces an uninterrupted one byte for byte. ``np.load`` reads them as usual.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile

import numpy as np

_EPOCH = (1980, 1, 1, 0, 0, 0)  # the zip format's earliest date


def _tmp_beside(path: str, ext: str = "") -> str:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, f".{os.path.basename(path)}.tmp{os.getpid()}{ext}")


def is_temp_name(name: str) -> bool:
    """True for the temporary names of :func:`atomic_savez` / :func:`write_text_atomic` (``.X.tmpPID``)."""
    return name.startswith(".") and ".tmp" in name


def write_npz(fileobj, arrays: dict, compressed: bool = False):
    """Arrays into a zip of ``.npy`` members (what ``np.savez`` writes) with fixed timestamps."""
    method = zipfile.ZIP_DEFLATED if compressed else zipfile.ZIP_STORED
    with zipfile.ZipFile(fileobj, "w", compression=method, allowZip64=True) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_EPOCH)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def npz_bytes(compressed: bool = False, **arrays) -> bytes:
    buf = io.BytesIO()
    write_npz(buf, arrays, compressed)
    return buf.getvalue()


def _named(e: OSError, path: str):
    """Make ``e`` name ``path`` where it names no file (a failed write: disk full), for the CLI's error line."""
    if e.filename is None:
        e.filename = os.fspath(path)


def atomic_savez(path: str, compressed: bool = False, **arrays):
    """Write ``arrays`` to ``path`` (.npz) so that readers see the whole file or nothing; deterministic bytes."""
    tmp = _tmp_beside(path)
    try:
        with open(tmp, "wb") as f:
            write_npz(f, arrays, compressed)
        os.replace(tmp, path)
    except OSError as e:
        _named(e, path)
        raise
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_bytes_atomic(path: str, data: bytes):
    tmp = _tmp_beside(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as e:
        _named(e, path)
        raise
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text_atomic(path: str, text: str):
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=1, sort_keys=False) + "\n")


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_npz_with_meta(path: str, keys, fmt: str, version: int, what: str) -> tuple[dict, dict]:
    """(meta, arrays) of a framework ``.npz`` (a JSON ``meta`` plus ``keys``), checked for format and version."""
    from .errors import CordexError

    if not os.path.isfile(path):
        raise CordexError(path, "no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "meta" not in z.files:
                raise CordexError(path, f"not a cordex {what} (no 'meta')")
            meta = json.loads(str(z["meta"]))
            missing = [k for k in keys if k not in z.files]
            if isinstance(meta, dict) and meta.get("format") == fmt and missing:
                raise CordexError(path, f"{what} lacks the arrays {', '.join(missing)}")
            arrays = {k: z[k] for k in keys if k in z.files}
    except CordexError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise CordexError(path, f"not a readable {what} ({str(e).splitlines()[0][:160] if str(e) else type(e).__name__})") from None
    from .errors import check_format

    return check_format(path, meta, fmt, version, what), arrays
