"""Grasp sets: the output of the Adapt stage, input of Verify.

A grasp set is one NumPy ``.npz`` file (readable with ``numpy.load`` alone, no cordex needed):

==================  ================  ====================================================
key                 shape / dtype     meaning
==================  ================  ====================================================
``meta``            str (JSON)        format "cordex-grasps", version, hand name, actuated and
                                      all joint names, fingers, objects (name + path relative
                                      to the file), energy term names, optimiser config
``root_pos``        (N, 3) float64    hand root (palm frame) position, object frame, metres
``root_quat``       (N, 4) float64    hand root orientation, (w, x, y, z), object frame
``q``               (N, dof) float64  actuated joint angles, in ``meta.actuated`` order
``q_full``          (N, J) float64    every joint (mimic joints included), ``meta.joints`` order
``object_index``    (N,) int32        index into ``meta.objects``
``hand_point``      (N, F) int32      resolved hand contact point of each finger (index into the
                                      hand's point table; ``meta.hand_point_links`` names the link)
``object_candidate`` (N, F) int32     resolved object candidate per finger, -1 without a target
``terms``           (N, T) float64    final energy terms, ``meta.terms`` order (unweighted)
``energy``          (N,) float64      final weighted energy; ``energy_initial`` before optimising
``contact_distance`` (N, F) float64   where each finger touches: distance to the object surface of
                                      the closest of its contact candidate points (middle and distal
                                      links; version 1: of its resolved hand point), NaN for fingers
                                      without a target
``target_distance`` (N, F) float64    distance to the resolved target candidate, NaN without one
``penetration``     (N,) float64      deepest hand-object interpenetration, metres
==================  ================  ====================================================
"""

from __future__ import annotations

import json
import os

import numpy as np

from .errors import CordexError
from .npz_io import atomic_savez, load_npz_with_meta

FORMAT, VERSION = "cordex-grasps", 2  # 2: contact_distance over all contact candidates of a finger
ARRAYS = ("root_pos", "root_quat", "q", "q_full", "object_index", "hand_point", "object_candidate", "terms", "energy",
          "energy_initial", "contact_distance", "target_distance", "penetration")


def save_grasps(path: str, meta: dict, arrays: dict):
    if not path.endswith(".npz"):
        raise CordexError(path, "grasp sets are .npz files")
    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise CordexError(path, f"missing arrays {missing}")
    n = len(arrays["root_pos"])
    for k in ARRAYS:
        if len(arrays[k]) != n:
            raise CordexError(path, f"array '{k}' has {len(arrays[k])} rows, expected {n}")
    for k in ("root_pos", "root_quat", "q"):
        if not np.all(np.isfinite(arrays[k])):
            raise CordexError(path, f"refusing to write non-finite '{k}'")
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    meta = dict(meta, format=FORMAT, version=VERSION)
    meta["objects"] = [dict(o, path=os.path.relpath(os.path.abspath(o["path"]), folder) if o.get("path") else None)
                       for o in meta.get("objects", [])]
    atomic_savez(path, meta=np.array(json.dumps(meta)), **{k: np.asarray(arrays[k]) for k in ARRAYS})


def load_grasps(path: str) -> tuple[dict, dict]:
    """(meta, arrays) of a grasp set; object paths in meta are made absolute."""
    meta, arrays = load_npz_with_meta(path, ARRAYS, FORMAT, VERSION, "grasp set")
    folder = os.path.dirname(os.path.abspath(path))
    for o in meta.get("objects", []):
        if o.get("path") and not os.path.isabs(o["path"]):
            o["path"] = os.path.normpath(os.path.join(folder, o["path"]))
    if arrays["q"].shape[1] != len(meta["actuated"]):
        raise CordexError(path, f"q has {arrays['q'].shape[1]} columns but the hand has {len(meta['actuated'])} actuated joints")
    bad = np.nonzero(~np.all(np.isfinite(np.concatenate([arrays["root_pos"], arrays["root_quat"], arrays["q"]], 1)), axis=1))[0]
    if len(bad):
        raise CordexError(path, f"grasp {int(bad[0])} has NaN or infinite pose/joint values")
    return meta, arrays
