"""Warp kernels that read a splatted grid at query points: each point takes the row of the voxel holding it (zeros
for a point outside the grid or not finite), and the gradient goes back to those rows. The row of each point is
found once (``point_rows_kernel``) and read by every kernel that reads or writes the rows.

Generic in the float type (float32 in production, float64 for gradient checks); the rows read out, and their
gradient read back, may also be float16 / bfloat16 (the grid's rows stay float32).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..grid_kernels import GRIDS, cell_index, in_grid


@wp.func
def voxel_of_point(pts: wp.array2d(dtype=Any), i: int, grid: Any):
    """Linear index of the voxel holding point ``i`` (``floor((p - origin) / voxel)`` per axis), or -1 outside the
    grid or for a non-finite point."""
    o = grid.origin
    v = grid.voxel
    zero = type(o[0])(0.0)
    fx = wp.floor((pts[i, 0] - o[0]) / v[0])
    fy = wp.floor((pts[i, 1] - o[1]) / v[1])
    fz = wp.floor((pts[i, 2] - o[2]) / v[2])
    n = grid.shape
    inside = fx >= zero and fy >= zero and fz >= zero  # False for NaN
    inside = inside and fx < type(o[0])(n[0]) and fy < type(o[0])(n[1]) and fz < type(o[0])(n[2])
    cell = int(-1)
    if inside:
        x = int(fx)
        y = int(fy)
        z = int(fz)
        if in_grid(grid, x, y, z):
            cell = cell_index(grid, x, y, z)
    return cell


@wp.kernel(enable_backward=False)
def point_rows_kernel(
    pts: wp.array2d(dtype=Any),
    voxels: int,
    points: int,
    grid: Any,
    cells: wp.array(dtype=wp.int32),
):
    """``cells[i]`` = the row ``b * voxels + voxel`` of the voxel holding point ``i`` (of batch entry ``b = i /
    points``), -1 where the point has none; one thread per point. The rows kernels read it instead of each
    (point, channel) thread finding the voxel again (three divisions and a floor per element)."""
    i = wp.tid()
    cell = voxel_of_point(pts, i, grid)
    if cell >= 0:
        cell = (i / points) * voxels + cell
    cells[i] = cell


@wp.kernel(enable_backward=False)
def voxel_rows_kernel(
    rows: wp.array2d(dtype=Any),
    cells: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=Any),
):
    """``out[i, c] = rows[cells[i], c]``, zero where ``cells[i] < 0``; one thread per (point, channel), channels
    fastest, so that neighbouring threads read and write neighbouring elements."""
    t = wp.tid()
    channels = out.shape[1]
    i = t / channels
    c = t - i * channels
    r = cells[i]
    if r >= 0:
        out[i, c] = out.dtype(rows[r, c])
    else:
        out[i, c] = out.dtype(0.0)


@wp.kernel(enable_backward=False)
def voxel_rows_backward_kernel(
    grad_out: wp.array2d(dtype=Any),
    cells: wp.array(dtype=wp.int32),
    grad_rows: wp.array2d(dtype=Any),
):
    """``grad_rows[cells[i], c] += grad_out[i, c]`` where ``cells[i] >= 0`` (atomic: points may share a voxel); one
    thread per (point, channel), channels fastest."""
    t = wp.tid()
    channels = grad_out.shape[1]
    i = t / channels
    c = t - i * channels
    r = cells[i]
    if r >= 0:
        wp.atomic_add(grad_rows, r, c, grad_rows.dtype(grad_out[i, c]))


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        register(point_rows_kernel, scalar, {"pts": a2, "grid": GRIDS[scalar]})
        register(voxel_rows_kernel, scalar, {"rows": a2, "out": a2}, half_storage="out")
        register(voxel_rows_backward_kernel, scalar, {"grad_out": a2, "grad_rows": a2}, half_storage="grad_out")


_register_overloads()
