"""Data: the synthetic driving world and nuScenes + SurroundOcc files, both in the batch format."""

from .nuscenes import NuScenesOccupancy
from .synthetic import SyntheticDataset, SyntheticWorld, collate

__all__ = ["SyntheticWorld", "SyntheticDataset", "NuScenesOccupancy", "collate"]
