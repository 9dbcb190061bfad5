"""Data: the synthetic driving world (nuScenes + SurroundOcc reading is to come; see the issues)."""

from .synthetic import SyntheticDataset, SyntheticWorld, collate

__all__ = ["SyntheticWorld", "SyntheticDataset", "collate"]
