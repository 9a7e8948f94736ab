"""Conditional flow matching over action chunks: a policy trained on twin recordings."""

from .checkpoint import CheckpointMismatch, load_checkpoint, save_checkpoint
from .config import REPRESENTATIONS, PolicyConfig
from .dataset import ChunkDataset, DemoArrays, build_dataset, observation
from .policy import Policy
from .train import TrainResult, train

__all__ = [
    "REPRESENTATIONS", "ChunkDataset", "CheckpointMismatch", "DemoArrays", "Policy",
    "PolicyConfig", "TrainResult", "build_dataset", "load_checkpoint", "observation",
    "save_checkpoint", "train",
]
