"""Submanifold sparse 3D convolution over Gaussians (a device-portable spconv ``SubMConv3d``)."""

from .op import SubmanifoldConv3d, submanifold_conv3d
from .plan import ConvPlan, override_conv_plan, plan_conv
from .rulebook import GaussianNeighbours, gaussian_neighbours

__all__ = ["GaussianNeighbours", "gaussian_neighbours", "submanifold_conv3d", "SubmanifoldConv3d", "ConvPlan",
           "plan_conv", "override_conv_plan"]
