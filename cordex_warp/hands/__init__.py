"""Hands: built-in models, loading any MJCF/URDF/USD hand, export.

>>> from cordex_warp.hands import load_hand
>>> hand = load_hand("inspire")          # or "shadow", or a path (see load_hand)
>>> hand.dof, hand.fingers
(6, ('thumb', 'index', 'middle', 'ring', 'little'))
"""

from __future__ import annotations

import os

from ..errors import CordexError
from .builtin import BUILTIN
from .model import FINGERS, POINT_KINDS, SEGMENTS, Geom, HandModel, Joint, Link, PointSet

EXPORT_FORMATS = ("usd", "urdf", "mjcf")


def list_hands() -> list[str]:
    return sorted(BUILTIN)


def load_hand(name_or_path: str, annotations: str | None = None) -> HandModel:
    """Load a built-in hand by name, a cordex hand USD file, or an MJCF/URDF file.

    MJCF (``.xml``/``.mjcf``) and URDF (``.urdf``) need an annotation file (``annotations``, or a
    ``<file>.cordex.json`` beside the model) naming fingers and tips, see
    :mod:`cordex_warp.hands.annotations`.
    """
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]()
    path = os.fspath(name_or_path)
    if not os.path.exists(path):
        raise CordexError(path, f"not a built-in hand ({', '.join(list_hands())}) and no such file")
    ext = os.path.splitext(path)[1].lower()
    if ext in (".usd", ".usda", ".usdc"):
        from ..scenes.hand_usd import read_hand_usd

        return read_hand_usd(path)
    from .annotations import load_annotations

    if annotations is None:
        beside = os.path.splitext(path)[0] + ".cordex.json"
        if not os.path.exists(beside):
            raise CordexError(path, "an MJCF/URDF hand needs an annotation file (--annotations FILE, "
                              f"or {os.path.basename(beside)} beside it)")
        annotations = beside
    ann = load_annotations(annotations)
    from .formats import from_mjcf, from_urdf

    if ext == ".urdf":
        return from_urdf(path, ann)
    if ext in (".xml", ".mjcf"):
        return from_mjcf(path, ann)
    raise CordexError(path, f"unknown hand file type '{ext}' (use .usd/.usda, .urdf, .xml/.mjcf)")


def export_hand(hand: HandModel, fmt: str, out: str, with_annotations: bool = True) -> list[str]:
    """Write ``hand`` as USD, URDF or MJCF. URDF/MJCF get an annotation file beside them."""
    import json

    from .annotations import annotations_of
    from .formats import to_mjcf, to_urdf, write_text_atomic

    if fmt not in EXPORT_FORMATS:
        raise CordexError(f"--format {fmt}", f"choose one of {', '.join(EXPORT_FORMATS)}")
    folder = os.path.dirname(os.path.abspath(out))
    os.makedirs(folder, exist_ok=True)
    if fmt == "usd":
        from ..scenes.hand_usd import write_hand_usd

        write_hand_usd(hand, out)
        return [out]
    write_text_atomic(out, to_urdf(hand) if fmt == "urdf" else to_mjcf(hand))
    written = [out]
    if with_annotations:
        ann_path = os.path.splitext(out)[0] + ".cordex.json"
        write_text_atomic(ann_path, json.dumps(annotations_of(hand), indent=1))
        written.append(ann_path)
    return written


__all__ = ["FINGERS", "POINT_KINDS", "SEGMENTS", "Geom", "HandModel", "Joint", "Link", "PointSet",
           "list_hands", "load_hand", "export_hand", "EXPORT_FORMATS"]
