"""Training of the GaussianAvatar model."""

from gavatar_cl.train.stage1 import TrainConfig, TrainingError, load_run, train_stage1

__all__ = ["TrainConfig", "TrainingError", "load_run", "train_stage1"]
