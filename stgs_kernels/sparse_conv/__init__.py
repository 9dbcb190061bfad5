"""Submanifold sparse 3D convolution over Gaussians (a device-portable spconv ``SubMConv3d``)."""

from .op import GaussianNeighbours, SubmanifoldConv3d, gaussian_neighbours, submanifold_conv3d

__all__ = ["GaussianNeighbours", "gaussian_neighbours", "submanifold_conv3d", "SubmanifoldConv3d"]
