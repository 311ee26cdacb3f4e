"""Grasp sets: the output of the Adapt stage, input of Verify.

A grasp set is one NumPy ``.npz`` file (readable with ``numpy.load`` alone, no cordex needed):

==================  ================  ====================================================
key                 shape / dtype     meaning
==================  ================  ====================================================
``meta``            str (JSON)        format "cordex-grasps", version, hand name, actuated and
                                      all joint names, fingers, objects (id, name, path relative
                                      to the file, SHA-256 of the object file), contacts files
                                      (relative), energy term names, optimiser config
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

import dataclasses
import json
import os

import numpy as np

from .errors import CordexError
from .npz_io import atomic_savez, load_npz_with_meta

# 2: contact_distance over all contact candidates of a finger; 3: objects carry their id and the
# SHA-256 of their file, paths of contacts and hand files are relative to the grasp set
FORMAT, VERSION = "cordex-grasps", 3
ARRAYS = ("root_pos", "root_quat", "q", "q_full", "object_index", "hand_point", "object_candidate", "terms", "energy",
          "energy_initial", "contact_distance", "target_distance", "penetration")


def _relative(path: str | None, folder: str) -> str | None:
    if not path or path == "builtin":
        return path
    return os.path.relpath(os.path.abspath(path), folder)


def _absolute(path: str | None, folder: str) -> str | None:
    if not path or path == "builtin" or os.path.isabs(path):
        return path
    return os.path.normpath(os.path.join(folder, path))


@dataclasses.dataclass
class GraspSet:
    """Grasps of one hand on one or more objects (format above); objects are joined by their id.

    In memory, object, contacts and hand-source paths are absolute (or as given); on disk relative
    to the file, so a folder of grasp sets and objects can be moved."""

    meta: dict
    arrays: dict

    def __post_init__(self):
        missing = [k for k in ARRAYS if k not in self.arrays]
        if missing:
            raise CordexError("grasp set", f"missing arrays {missing}")
        n = len(self.arrays["root_pos"])
        for k in ARRAYS:
            if len(self.arrays[k]) != n:
                raise CordexError("grasp set", f"array '{k}' has {len(self.arrays[k])} rows, expected {n}")
        for o in self.meta.setdefault("objects", []):
            o.setdefault("id", o.get("name"))

    def __len__(self) -> int:
        return len(self.arrays["root_pos"])

    @property
    def hand(self) -> str:
        return self.meta.get("hand", "")

    @property
    def object_ids(self) -> list[str]:
        return [o["id"] for o in self.meta["objects"]]

    def of_object(self, object_id: str) -> np.ndarray:
        """Indices of the grasps of object ``object_id``."""
        ids = self.object_ids
        if object_id not in ids:
            raise CordexError(f"object '{object_id}'", f"has no grasps in this set (objects: {', '.join(ids)})")
        return np.nonzero(self.arrays["object_index"] == ids.index(object_id))[0]

    def select(self, idx) -> "GraspSet":
        """The grasps ``idx``, with the objects they use (re-indexed)."""
        idx = np.asarray(idx, np.int64)
        used = sorted(set(self.arrays["object_index"][idx].tolist()))
        remap = np.full(len(self.meta["objects"]), -1, np.int32)
        remap[used] = np.arange(len(used))
        arrays = {k: np.asarray(v)[idx] for k, v in self.arrays.items()}
        arrays["object_index"] = remap[arrays["object_index"]].astype(np.int32)
        meta = dict(self.meta, objects=[self.meta["objects"][i] for i in used])
        if isinstance(self.meta.get("contacts"), list) and len(self.meta["contacts"]) == len(self.meta["objects"]):
            meta["contacts"] = [self.meta["contacts"][i] for i in used]
        return GraspSet(meta, arrays)

    @staticmethod
    def concat(sets: list["GraspSet"]) -> "GraspSet":
        """One set of the grasps of ``sets`` (one hand), objects joined by id, in order."""
        if not sets:
            raise CordexError("grasp sets", "nothing to join")
        hands = {s.hand for s in sets}
        if len(hands) != 1:
            raise CordexError("grasp sets", f"are of different hands ({', '.join(sorted(hands))})")
        objects, contacts, index, arrays = [], [], {}, {k: [] for k in ARRAYS}
        for s in sets:
            local = []
            for i, o in enumerate(s.meta["objects"]):
                if o["id"] not in index:
                    index[o["id"]] = len(objects)
                    objects.append(o)
                    cs = s.meta.get("contacts")
                    contacts.append(cs[i] if isinstance(cs, list) and i < len(cs) else None)
                local.append(index[o["id"]])
            for k in ARRAYS:
                v = np.asarray(s.arrays[k])
                arrays[k].append(np.asarray(local, np.int32)[v] if k == "object_index" else v)
        meta = dict(sets[0].meta, objects=objects, contacts=contacts)
        return GraspSet(meta, {k: np.concatenate(v) for k, v in arrays.items()})

    def within_limits(self, hand, where: str, clamp: bool = False, warn=None) -> "GraspSet":
        """This set if every actuated joint is within ``hand``'s limits (1e-6 rad); else, with
        ``clamp``, a copy clamped to them (``warn`` told how many grasps), or an error naming the
        first grasp outside them."""
        q = self.arrays["q"]
        over = np.maximum(np.maximum(q - hand.upper, hand.lower - q), 0).max(1) if len(q) else np.zeros(0)
        if not np.any(over > 1e-6):
            return self
        if not clamp:
            bad = int(np.argmax(over))
            raise CordexError(f"{where} grasp {bad}", f"joint values up to {np.degrees(over.max()):.1f} degrees outside the limits "
                                                      f"of hand '{hand.name}' (--clamp to clamp them)")
        if warn is not None:
            warn(f"clamped the joints of {int(np.sum(over > 1e-6))} grasp(s) to the limits of hand '{hand.name}'")
        arrays = dict(self.arrays)
        arrays["q"] = np.clip(q, hand.lower, hand.upper)
        arrays["q_full"] = hand.full_q(arrays["q"])
        return GraspSet(self.meta, arrays)

    def save(self, path: str):
        if not path.endswith(".npz"):
            raise CordexError(path, "grasp sets are .npz files")
        for k in ("root_pos", "root_quat", "q"):
            if not np.all(np.isfinite(self.arrays[k])):
                raise CordexError(path, f"refusing to write non-finite '{k}'")
        folder = os.path.dirname(os.path.abspath(path))
        meta = dict(self.meta, format=FORMAT, version=VERSION)
        meta["objects"] = [dict(o, path=_relative(o.get("path"), folder)) for o in self.meta.get("objects", [])]
        if isinstance(meta.get("contacts"), list):
            meta["contacts"] = [_relative(c, folder) for c in meta["contacts"]]
        if meta.get("hand_source"):
            meta["hand_source"] = _relative(meta["hand_source"], folder)
        atomic_savez(path, meta=np.array(json.dumps(meta)), **{k: np.asarray(self.arrays[k]) for k in ARRAYS})

    @staticmethod
    def load(path: str) -> "GraspSet":
        """A grasp set, checked: joint count against its hand's actuated joints, finite poses and
        joints, unit-norm-able quaternions, object indices in range."""
        meta, arrays = load_npz_with_meta(path, ARRAYS, FORMAT, VERSION, "grasp set")
        if meta.get("frame") == "camera":
            raise CordexError(path, "holds grasps in the camera frame of an observation, with no object (`cordex predict` without "
                                    "the object): predict with --object OBJ to verify, view or export them")
        n = len(arrays["root_pos"])
        for k in ARRAYS:
            if np.ndim(arrays[k]) == 0 or len(arrays[k]) != n:
                raise CordexError(path, f"array '{k}' has {np.shape(arrays[k])[:1] or 'no'} rows, expected {n}")
        folder = os.path.dirname(os.path.abspath(path))
        for o in meta.get("objects", []):
            o["path"] = _absolute(o.get("path"), folder)
            o.setdefault("id", o.get("name"))
        if isinstance(meta.get("contacts"), list):
            meta["contacts"] = [_absolute(c, folder) for c in meta["contacts"]]
        if meta.get("hand_source"):
            meta["hand_source"] = _absolute(meta["hand_source"], folder)
        q = arrays["q"]
        if q.ndim != 2 or arrays["root_pos"].shape != (len(q), 3) or arrays["root_quat"].shape != (len(q), 4):
            raise CordexError(path, f"bad array shapes: root_pos {arrays['root_pos'].shape}, root_quat "
                                    f"{arrays['root_quat'].shape}, q {q.shape} (need (N, 3), (N, 4), (N, dof))")
        for k in ("root_pos", "root_quat", "q"):
            if not np.issubdtype(arrays[k].dtype, np.floating):
                raise CordexError(path, f"'{k}' must hold floats, not {arrays[k].dtype}")
        if len(meta.get("actuated") or []) != q.shape[1]:
            raise CordexError(path, f"q has {q.shape[1]} columns but the hand has {len(meta.get('actuated') or [])} actuated joints")
        bad = np.nonzero(~np.all(np.isfinite(np.concatenate([arrays["root_pos"], arrays["root_quat"], q], 1)), axis=1))[0]
        if len(bad):
            raise CordexError(path, f"grasp {int(bad[0])} has NaN or infinite pose/joint values")
        norms = np.linalg.norm(arrays["root_quat"], axis=1)
        if len(norms) and norms.min() < 1e-6:
            raise CordexError(path, f"grasp {int(np.argmin(norms))} has a zero root quaternion")
        oi = arrays["object_index"]
        if not np.issubdtype(oi.dtype, np.integer):
            raise CordexError(path, f"'object_index' must hold integers, not {oi.dtype}")
        if len(oi) and (oi.min() < 0 or oi.max() >= len(meta.get("objects", []))):
            raise CordexError(path, f"object_index out of range for {len(meta.get('objects', []))} objects")
        return GraspSet(meta, arrays)


def pose_grasp_set(hand, root_pos, root_quat, q, objects: list[dict] | None = None, object_index=None, **meta) -> GraspSet:
    """A grasp set of bare poses of ``hand`` (no targets, energies or contact measurements: zeros and
    -1 there, NaN distances): ``objects`` the meta entries ({"id", "path", ...}; none for grasps in
    another frame, whose ``object_index`` is then -1), ``meta`` extra meta keys (e.g. ``stage``)."""
    q = hand.check_q(q)
    n, f = len(q), len(hand.fingers)
    objects = list(objects or [])
    oi = np.asarray(object_index if object_index is not None else np.full(n, 0 if objects else -1), np.int32).reshape(n)
    arrays = dict(root_pos=np.asarray(root_pos, np.float64).reshape(n, 3), root_quat=np.asarray(root_quat, np.float64).reshape(n, 4),
                  q=q, q_full=hand.full_q(q), object_index=oi, hand_point=np.zeros((n, f), np.int32),
                  object_candidate=np.full((n, f), -1, np.int32), terms=np.zeros((n, 0)), energy=np.zeros(n),
                  energy_initial=np.zeros(n), contact_distance=np.full((n, f), np.nan), target_distance=np.full((n, f), np.nan),
                  penetration=np.zeros(n))
    base = {"hand": hand.name, "hand_source": "builtin" if hand.source == "builtin" else hand.source, "actuated": list(hand.actuated),
            "joints": hand.joint_names, "fingers": list(hand.fingers), "terms": [],
            "hand_point_links": [hand.links[i].name for i in hand.points.link], "objects": objects, "contacts": [None] * len(objects)}
    return GraspSet({**base, **meta}, arrays)


def save_grasps(path: str, meta: dict, arrays: dict):
    GraspSet(meta, arrays).save(path)


def load_grasps(path: str) -> tuple[dict, dict]:
    """(meta, arrays) of a grasp set; object paths in meta are made absolute."""
    g = GraspSet.load(path)
    return g.meta, g.arrays
