"""Warp start-up in one place: quiet logging (module-load chatter off), init, and the device check."""

from __future__ import annotations

import logging


def init_warp(device: str | None = None) -> str:
    """Initialise Warp quietly and return the device to use (``cuda:0`` if present, else ``cpu``);
    a named device that Warp does not see here is refused, naming the devices it does see."""
    import warp as wp

    wp.config.log_level = logging.WARNING
    wp.init()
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
