"""Conditional flow matching over action chunks: a policy trained on twin recordings."""

from .batched import CFMBatchPolicy, load_checkpoint_policy
from .checkpoint import CheckpointMismatch, deploy_copy, load_checkpoint, save_checkpoint
from .config import IMAGE_REPRS, REPRESENTATIONS, PolicyConfig
from .dataset import ChunkDataset, DemoArrays, build_dataset, build_mixed_dataset, observation
from .images import DemoImages
from .policy import Policy
from .train import TrainResult, train

__all__ = [
    "IMAGE_REPRS", "REPRESENTATIONS", "CFMBatchPolicy", "ChunkDataset", "CheckpointMismatch",
    "DemoArrays", "DemoImages", "Policy", "PolicyConfig", "TrainResult", "build_dataset",
    "deploy_copy",
    "build_mixed_dataset", "load_checkpoint", "load_checkpoint_policy", "observation",
    "save_checkpoint", "train",
]
