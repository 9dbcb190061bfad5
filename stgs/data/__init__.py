"""Data: the synthetic driving world (nuScenes + SurroundOcc reading is to come; see the issues)."""

from .synthetic import SyntheticWorld

__all__ = ["SyntheticWorld"]
