"""Training the DualDiff refiner (paper §Loss Function, §Implementation Details): triplets and the trainer.

    dualdiff3d-make-triplets --scenes SCENE [SCENE ...] --out-dir triplets     # plain 3DGS runs -> triplets
                                                                               # (the job: dualdiff3d_ns.jobs)
    dualdiff3d-train-refiner --triplets triplets --init-weights DIFIX_FOLDER   # L2 + LPIPS + 0.1 Gram, Adam
"""

from .forward import TrainableRefiner, refine_for_training
from .losses import (
    DIFIX_GRAM_WEIGHTS,
    VGG16_GRAM_LAYERS,
    RefinerLoss,
    RefinerLossConfig,
    VGG16Features,
    gram_loss_from_features,
    gram_matrices,
)
from .trainer import RefinerTrainConfig, RefinerTrainer, TrainConfigError, find_latest_checkpoint, trainable_parameters
from .triplets import TripletDataset, TripletsError, read_manifest

__all__ = [
    "DIFIX_GRAM_WEIGHTS",
    "RefinerLoss",
    "RefinerLossConfig",
    "RefinerTrainConfig",
    "RefinerTrainer",
    "TrainConfigError",
    "TrainableRefiner",
    "TripletDataset",
    "TripletsError",
    "VGG16Features",
    "VGG16_GRAM_LAYERS",
    "find_latest_checkpoint",
    "gram_loss_from_features",
    "gram_matrices",
    "read_manifest",
    "refine_for_training",
    "trainable_parameters",
]
