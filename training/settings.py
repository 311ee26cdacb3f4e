"""Settings of predictor training that the CLI reads without importing torch (section ``train``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from cordex_warp.config import Choice, setting, validate


class Preset(Choice):
    """Model sizes (``PredictorConfig.preset``)."""

    TINY = "tiny"  # CPU tests
    SMALL = "small"  # trains usefully in minutes on one GPU
    DEFAULT = "default"  # the paper's sizes


@dataclass(kw_only=True)
class TrainConfig:
    """Settings of predictor training (section ``train``)."""

    SECTION: ClassVar[str] = "train"
    preset: Preset = setting(Preset.SMALL, choices=Preset, help="model size: tiny (tests), small (minutes on one GPU), default (the paper's)")
    hand_points: int = setting(512, min=16, max=8192, help="points of the hand's D(R,O) cloud (D(R,O): 512), sampled over its links")
    steps: int = setting(5000, min=1, max=10_000_000, help="optimiser steps in all (a resumed training may raise it)")
    batch: int = setting(8, min=1, max=4096, help="samples per step and process (per GPU under torchrun)")
    lr: float = setting(1e-4, min=0, min_exclusive=True, max=1.0, help="Adam learning rate (D(R,O): 1e-4)")
    warmup: int = setting(100, min=0, help="steps of linear learning-rate warm-up")
    weight_decay: float = setting(0.0, min=0, help="Adam weight decay (L2, unitless)")
    grad_clip: float = setting(1.0, min=0, help="gradient norm clip (0: none; D(R,O) clips at 0.1)")
    max_seconds: float = setting(0.0, min=0, help="seconds: stop (with a checkpoint) after this much training in one call, "
                                 "to be resumed by the next (0: no limit)")
    checkpoint_every: int = setting(100, min=1, help="steps between checkpoints (last.pt)")
    val_every: int = setting(250, min=1, help="steps between validations on the run's val split (and at the end)")
    val_batches: int = setting(4, min=1, max=10000, help="batches per validation (fixed: the same samples every time)")
    seed: int = setting(0, min=0, help="seed of the weights' initialisation and the model's own sampling")

    def __post_init__(self):
        validate(self)


__all__ = ["Preset", "TrainConfig"]
