"""The learner (torch): training samples (:mod:`.samples`: rendered on the device or read from a run's
render dataset; :mod:`.data`: a render dataset as a torch ``Dataset``), the CorDex network and its
ablations (:mod:`.model`), its losses (:mod:`.losses`), differentiable hand FK (:mod:`.kinematics`),
grasp recovery from a D(R,O) distance matrix (:mod:`.recovery`), the training loop (:mod:`.train`,
settings in :mod:`.settings`) and prediction from one RGB-D observation (:mod:`.predict`). Names load
on first use, so that importing one module does not import torch for the others."""

import importlib

_EXPORTS = {
    "RenderViews": "data",
    "TorchHandFK": "kinematics",
    "RecoveryConfig": "recovery", "HandCloud": "recovery", "GraspRecovery": "recovery", "hand_cloud": "recovery",
    "hand_object_distances": "recovery", "multilaterate": "recovery", "kabsch": "recovery", "link_transforms": "recovery",
    "solve_ik": "recovery", "recover_grasps": "recovery", "recovered_grasp_set": "recovery", "write_recovered_grasps": "recovery",
    "PredictorConfig": "model", "Variant": "model", "ImageEncoder": "model", "Prediction": "model", "GraspPredictor": "model",
    "LossWeights": "losses", "grasp_losses": "losses",
    "SampleConfig": "samples", "SampleSource": "samples", "Observation": "samples", "TrainingBatch": "samples",
    "RenderedSamples": "samples", "DatasetSamples": "samples", "make_source": "samples", "observation_from_images": "samples",
    "verified_grasps": "samples",
    "Preset": "settings", "TrainConfig": "settings", "train": "train", "load_checkpoint": "train",
    "Predictor": "predict", "read_observation": "predict", "write_observation": "predict", "render_observation": "predict",
    "write_predicted_grasps": "predict",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
