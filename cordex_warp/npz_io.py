"""Atomic writes of the framework's NumPy files (a temporary name, then a rename); text files: hands.formats.write_text_atomic."""

from __future__ import annotations

import json
import os

import numpy as np


def _tmp_beside(path: str, ext: str) -> str:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, f".{os.path.basename(path)}.tmp{os.getpid()}{ext}")


def atomic_savez(path: str, compressed: bool = False, **arrays):
    """``np.savez`` into ``path`` so that readers see the whole file or nothing."""
    tmp = _tmp_beside(path, ".npz")
    try:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def load_npz_with_meta(path: str, keys, fmt: str, version: int, what: str) -> tuple[dict, dict]:
    """(meta, arrays) of a framework ``.npz`` (a JSON ``meta`` plus ``keys``), checked for format and version."""
    from .errors import CordexError

    if not os.path.isfile(path):
        raise CordexError(path, "no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {k: z[k] for k in keys}
    except (OSError, ValueError, KeyError) as e:
        raise CordexError(path, f"not a readable {what} ({str(e).splitlines()[0][:160]})") from None
    if not isinstance(meta, dict) or meta.get("format") != fmt:
        raise CordexError(path, f"not a cordex {what}")
    if int(meta.get("version", 0)) > version:
        raise CordexError(path, f"{what} version {meta.get('version')} is newer than this cordex ({version})")
    return meta, arrays
