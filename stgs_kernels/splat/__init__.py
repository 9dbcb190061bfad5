"""Gaussian-to-voxel splatting (additive and probabilistic), forward and backward."""

from .op import splat_gaussians, splat_gaussians_cov

__all__ = ["splat_gaussians", "splat_gaussians_cov"]
