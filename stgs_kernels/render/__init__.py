"""Ray casting of labelled voxel grids into cameras (synthetic images and occupancy pictures)."""

from .op import DEFAULT_PALETTE, render_voxels

__all__ = ["render_voxels", "DEFAULT_PALETTE"]
