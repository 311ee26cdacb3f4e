"""Warp start-up in one place: quiet logging (module-load chatter off) and init."""

from __future__ import annotations

import logging


def init_warp(device: str | None = None) -> str:
    """Initialise Warp quietly and return the device to use (``cuda:0`` if present, else ``cpu``)."""
    import warp as wp

    wp.config.log_level = logging.WARNING
    wp.init()
    return device or ("cuda:0" if wp.is_cuda_available() else "cpu")
