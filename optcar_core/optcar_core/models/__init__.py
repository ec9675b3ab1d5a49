"""Learned kinodynamic models: the FKD architectures (``fkd``), their loss (``loss``) and checkpoints
(``checkpoint``)."""

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .fkd import (
    ARCHS,
    FKD,
    IKD,
    FKDConfig,
    KinodynamicModel,
    Normalisation,
    Prediction,
    build_model,
    compute_normalisation,
    parameter_count,
    to_world,
)
from .loss import LossTerms, fkd_loss, ikd_loss

__all__ = [
    "ARCHS",
    "FKD",
    "IKD",
    "FKDConfig",
    "KinodynamicModel",
    "Normalisation",
    "Prediction",
    "build_model",
    "compute_normalisation",
    "parameter_count",
    "to_world",
    "LossTerms",
    "fkd_loss",
    "ikd_loss",
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
]
