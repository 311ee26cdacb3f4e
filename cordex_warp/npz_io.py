"""Atomic writes of the framework's NumPy files (a temporary name, then a rename); text files: hands.formats.write_text_atomic."""

from __future__ import annotations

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
