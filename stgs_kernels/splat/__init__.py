"""Gaussian-to-voxel splatting (additive and probabilistic), forward and backward."""

from .op import splat_gaussians, splat_gaussians_cov
from .plan import SplatPlan, override_plan, plan_splat

__all__ = ["splat_gaussians", "splat_gaussians_cov", "SplatPlan", "plan_splat", "override_plan"]
