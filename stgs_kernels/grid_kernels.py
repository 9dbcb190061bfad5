"""The voxel grid as the kernels see it: one struct argument per float type, and the functions on it.

A grid has ``origin`` (its minimum corner, metres), ``voxel`` (the voxel's edge along each axis) and ``shape``
(voxels along x, y, z). Cell ``(i, j, k)`` has its centre at ``origin + (index + 0.5) * voxel`` and the linear
index ``(i * ny + j) * nz + k`` (z fastest), as :class:`stgs_kernels.GridSpec` lays grids out. Op modules make
the struct with ``stgs_kernels._warp.grid_arg``.
"""

from __future__ import annotations

from typing import Any

import warp as wp


@wp.struct
class Grid32:
    """A :class:`~stgs_kernels.GridSpec` as the float32 kernels read it (minimum corner, voxel edges, shape)."""

    origin: wp.vec3f
    voxel: wp.vec3f
    shape: wp.vec3i


@wp.struct
class Grid64:
    """:class:`Grid32` for the float64 kernels."""

    origin: wp.vec3d
    voxel: wp.vec3d
    shape: wp.vec3i


# the grid struct of each kernel precision
GRIDS = {wp.float32: Grid32, wp.float64: Grid64}


@wp.func
def cell_index(grid: Any, x: int, y: int, z: int):
    """Linear index of cell (x, y, z), z fastest."""
    return (x * grid.shape[1] + y) * grid.shape[2] + z


@wp.func
def cell_centre(grid: Any, axis: int, index: int):
    """Coordinate along ``axis`` of the centre of the cells with that ``index``."""
    return grid.origin[axis] + (type(grid.origin[axis])(index) + type(grid.origin[axis])(0.5)) * grid.voxel[axis]


@wp.func
def in_grid(grid: Any, x: int, y: int, z: int):
    """Whether cell (x, y, z) lies in the grid."""
    return x >= 0 and y >= 0 and z >= 0 and x < grid.shape[0] and y < grid.shape[1] and z < grid.shape[2]
