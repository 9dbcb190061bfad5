"""Submanifold sparse 3D convolution over Gaussians (a device-portable spconv ``SubMConv3d``)."""

from .op import SubmanifoldConv3d, submanifold_conv3d
from .rulebook import GaussianNeighbours, gaussian_neighbours

__all__ = ["GaussianNeighbours", "gaussian_neighbours", "submanifold_conv3d", "SubmanifoldConv3d"]
