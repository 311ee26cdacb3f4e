"""The learner's torch side: datasets (:mod:`.data`), differentiable hand FK (:mod:`.kinematics`) and
grasp recovery from a D(R,O) distance matrix (:mod:`.recovery`). Names load on first use, so that
importing one module does not import torch for the others."""

import importlib

_EXPORTS = {
    "RenderViews": "data",
    "TorchHandFK": "kinematics",
    "RecoveryConfig": "recovery", "HandCloud": "recovery", "GraspRecovery": "recovery", "hand_cloud": "recovery",
    "hand_object_distances": "recovery", "multilaterate": "recovery", "kabsch": "recovery", "link_transforms": "recovery",
    "solve_ik": "recovery", "recover_grasps": "recovery", "recovered_grasp_set": "recovery", "write_recovered_grasps": "recovery",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
