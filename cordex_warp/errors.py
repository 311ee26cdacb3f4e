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
