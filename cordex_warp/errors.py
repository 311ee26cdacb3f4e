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


def read_versioned_json(path: str, fmt: str, version: int, what: str) -> dict:
    """Read a cordex JSON file, checking its ``format`` tag and that its ``version`` is known."""
    import json

    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CordexError(path, f"cannot read {what}: {e}") from None
    if not isinstance(d, dict) or d.get("format") != fmt:
        raise CordexError(path, f"not a {what} (need \"format\": \"{fmt}\")")
    try:
        v = int(d.get("version", 0))
    except (TypeError, ValueError):
        raise CordexError(path, f"bad version {d.get('version')!r}") from None
    if v > version:
        raise CordexError(path, f"{what} version {v} is newer than this cordex ({version})")
    return d
