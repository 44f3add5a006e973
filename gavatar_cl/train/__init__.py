"""Training of the GaussianAvatar model: the shared loop and both stages (the run folder
they write is :mod:`gavatar_cl.runs`; ``gavatar train``'s job is :mod:`gavatar_cl.app.train`)."""

from gavatar_cl.train.loop import TrainingError
from gavatar_cl.train.stage1 import TrainConfig, train_stage1
from gavatar_cl.train.stage2 import Stage2Config, export_between_stages, train_stage2

__all__ = ["Stage2Config", "TrainConfig", "TrainingError", "export_between_stages",
           "train_stage1", "train_stage2"]
