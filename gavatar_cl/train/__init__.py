"""Training of the GaussianAvatar model: run folders, the shared loop, both stages."""

from gavatar_cl.train.runs import TrainingError, latest_stage, load_run
from gavatar_cl.train.stage1 import TrainConfig, train_stage1
from gavatar_cl.train.stage2 import Stage2Config, export_between_stages, train_stage2

__all__ = ["Stage2Config", "TrainConfig", "TrainingError", "export_between_stages",
           "latest_stage", "load_run", "train_stage1", "train_stage2"]
