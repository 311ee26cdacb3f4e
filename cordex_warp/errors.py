"""Errors raised for bad input.

Every error names the input it is about (a file, a prim, a grasp index, a joint), so that the
CLI can print one clear line and exit non-zero.
"""

from __future__ import annotations


class CordexError(ValueError):
    """Bad input to a cordex stage. ``str(err)`` names the offending input."""

    def __init__(self, subject: str, problem: str):
        self.subject = str(subject)
        self.problem = problem
        super().__init__(f"{self.subject}: {problem}")

    def __reduce__(self):  # crosses process boundaries (executors) whole
        return (CordexError, (self.subject, self.problem))


def read_versioned_json(path: str, fmt: str, version: int, what: str) -> dict:
    """Read a cordex JSON file, checking its ``format`` tag and that its ``version`` is known."""
    import json

    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, ValueError) as e:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise CordexError(path, f"cannot read {what}: {str(e).splitlines()[0][:160]}") from None
    return check_format(path, d, fmt, version, what)


def check_format(path: str, d, fmt: str, version: int, what: str) -> dict:
    """``d`` if it is a dict tagged ``"format": fmt`` with a ``version`` this cordex reads; else an
    error naming ``path`` (every versioned file of the framework: JSON, manifests, .npz metadata)."""
    if not isinstance(d, dict) or d.get("format") != fmt:
        raise CordexError(path, f"not a cordex {what} (need \"format\": \"{fmt}\")")
    try:
        v = int(d.get("version", 0))
    except (TypeError, ValueError):
        raise CordexError(path, f"bad {what} version {d.get('version')!r}") from None
    if v > version:
        raise CordexError(path, f"written by a newer cordex ({what} version {v}, this cordex reads up to {version}); "
                                f"upgrade cordex-warp")
    return d


def check_output(path: str, kind: str = "file", exts: tuple = (), inputs=()) -> str:
    """Refuse an output path that cannot be written as asked, before any work starts: a file
    where a folder is wanted or the other way round, a parent that is a file, a wrong extension,
    a folder without write permission, one of the command's ``inputs``. Returns the path."""
    import os

    p = os.path.abspath(path)
    for i in inputs:
        if i and os.path.exists(i) and os.path.exists(p) and os.path.samefile(i, p):
            raise CordexError(path, "is also an input of this command; write the output elsewhere")
    if exts and kind == "file" and not p.endswith(tuple(exts)):
        raise CordexError(path, f"the output must end in {' or '.join(exts)}")
    if kind == "file" and os.path.isdir(p):
        raise CordexError(path, "is a folder; the output is a file")
    if kind == "folder" and os.path.isfile(p):
        raise CordexError(path, "is a file; the output is a folder")
    parent = os.path.dirname(p)
    while parent and not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if parent and not os.path.isdir(parent):
        raise CordexError(path, f"cannot be written: {parent} is a file")
    if parent and not os.access(parent, os.W_OK):
        raise CordexError(path, f"cannot be written: no permission to write in {parent}")
    return path
