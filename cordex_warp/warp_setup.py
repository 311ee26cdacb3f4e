"""Warp start-up in one place: quiet logging (module-load chatter off), init, and the device check."""

from __future__ import annotations

import logging


def init_warp(device: str | None = None) -> str:
    """Initialise Warp quietly and return the device to use (``cuda:0`` if present, else ``cpu``);
    a named device that Warp does not see here is refused, naming the devices it does see."""
    import warp as wp

    wp.config.log_level = logging.WARNING
    _init_quietly(wp)
    if device is None:
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    names = [str(d) for d in wp.get_devices()]
    dev = str(device).strip()
    if dev == "cuda" and wp.is_cuda_available():
        dev = "cuda:0"
    if dev not in names:
        from .errors import CordexError

        raise CordexError(f"--device {device}", f"not a Warp device on this machine (devices: {', '.join(names)})")
    return dev


_DRIVER_NOTE = ("Could not find or load the NVIDIA CUDA driver", "GPU execution will not be")


def _init_quietly(wp):
    """``wp.init()`` without the native line it prints on machines with no CUDA driver (the CPU is
    then used, and a ``--device cuda:0`` is refused with a clear error); anything else passes."""
    import os
    import sys
    import tempfile

    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # a captured stream without a descriptor
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), fd)
        try:
            wp.init()
        finally:
            os.dup2(saved, fd)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode("utf-8", "replace")
    for line in text.splitlines():
        if not any(n in line for n in _DRIVER_NOTE):
            sys.stderr.write(line + "\n")
