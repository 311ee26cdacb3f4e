"""Shared by the benchmark scripts (run as ``python benchmarks/bench_*.py``, so importable by name)."""

from __future__ import annotations

import os
import subprocess


def git_commit() -> str:
    """The commit measured: ``$CORDEX_COMMIT`` when set (a copied tree's .git may be stale), else
    ``git rev-parse --short HEAD``, else ""."""
    if os.environ.get("CORDEX_COMMIT"):
        return os.environ["CORDEX_COMMIT"]
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""
