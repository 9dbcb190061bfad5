"""Warp kernel for the support box of each Gaussian: the voxels a splat visits (its ``sigma`` ellipsoid's
bounding box, or GaussianFormer's cube) and how many chunks of ``chunk_size`` voxels cover that box.

Generic in the float type (float32 in production, float64 for gradient checks).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..grid_kernels import GRIDS

SUPPORT_ELLIPSOID = 0
SUPPORT_CUBE = 1


@wp.func
def axis_range_ellipsoid(m: Any, half: Any, origin: Any, voxel: Any, n: int):
    """First and last voxel index whose centre lies within ``half`` of ``m`` (clamped to the grid)."""
    h = type(m)(0.5)
    lo = wp.ceil((m - half - origin) / voxel - h)
    hi = wp.floor((m + half - origin) / voxel - h)
    lo = wp.max(lo, type(m)(0.0))
    hi = wp.min(hi, type(m)(n - 1))
    return wp.vec2i(int(lo), int(hi))


@wp.func
def axis_range_cube(m: Any, radius: Any, origin: Any, voxel: Any, n: int):
    """GaussianFormer's cube: the mean's voxel index +- ceil(radius / voxel) voxels (clamped)."""
    centre = wp.floor((m - origin) / voxel)
    r = wp.ceil(radius / voxel)
    lo = wp.max(centre - r, type(m)(0.0))
    hi = wp.min(centre + r, type(m)(n - 1))
    return wp.vec2i(int(lo), int(hi))


@wp.func
def row_max(a: Any, i: int):
    """The largest entry of row ``i`` of a 2-D array (one column: the entry itself)."""
    r = a[i, 0]
    for j in range(1, a.shape[1]):
        r = wp.max(r, a[i, j])
    return r


@wp.kernel(enable_backward=False)
def support_kernel(
    means: wp.array2d(dtype=Any),
    inv_cov: wp.array2d(dtype=Any),
    cube_radius: wp.array2d(dtype=Any),
    valid: wp.array(dtype=wp.bool),
    support: int,
    sigma: Any,
    min_cube_voxels: int,
    grid: Any,
    chunk_size: int,
    box: wp.array2d(dtype=wp.int32),
    chunks: wp.array(dtype=wp.int64),
):
    """Support box (first index and size per axis) and chunk count of each Gaussian; for cube support the
    cube's half-width is ``sigma`` times the largest entry of the Gaussian's row of ``cube_radius`` (one column,
    or its three scales).

    Gaussians flagged invalid, with non-finite mean or inverse covariance, or whose inverse covariance
    is not positive definite get an empty box.
    """
    i = wp.tid()
    zero = type(sigma)(0.0)
    mx = means[i, 0]
    my = means[i, 1]
    mz = means[i, 2]
    # the matrix divided by its largest diagonal entry t: the positive-definiteness test and the box are
    # scale-free, so very large Gaussians (entries ~1e-16, determinant below float32's range) and very
    # thin ones keep their box instead of failing the test through an underflowed or overflowed determinant
    t = wp.max(wp.max(inv_cov[i, 0], inv_cov[i, 3]), inv_cov[i, 5])
    finite = wp.isfinite(mx) and wp.isfinite(my) and wp.isfinite(mz) and wp.isfinite(t) and t > zero
    t = wp.where(finite, t, type(sigma)(1.0))
    a00 = inv_cov[i, 0] / t
    a01 = inv_cov[i, 1] / t
    a02 = inv_cov[i, 2] / t
    a11 = inv_cov[i, 3] / t
    a12 = inv_cov[i, 4] / t
    a22 = inv_cov[i, 5] / t
    c00 = a11 * a22 - a12 * a12
    c11 = a00 * a22 - a02 * a02
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)
    finite = finite and wp.isfinite(det)
    finite = finite and wp.isfinite(a00) and wp.isfinite(a01) and wp.isfinite(a02)
    finite = finite and wp.isfinite(a11) and wp.isfinite(a12) and wp.isfinite(a22)
    ok = valid[i] and finite and a00 > zero and c22 > zero and det > zero
    rx = wp.vec2i(0, -1)
    ry = wp.vec2i(0, -1)
    rz = wp.vec2i(0, -1)
    if ok:
        o = grid.origin
        v = grid.voxel
        n = grid.shape
        if support == SUPPORT_CUBE:
            rad = row_max(cube_radius, i) * sigma
            cells = type(sigma)(min_cube_voxels)
            rx = axis_range_cube(mx, wp.max(rad, cells * v[0]), o[0], v[0], n[0])
            ry = axis_range_cube(my, wp.max(rad, cells * v[1]), o[1], v[1], n[1])
            rz = axis_range_cube(mz, wp.max(rad, cells * v[2]), o[2], v[2], n[2])
        else:
            # Sigma_jj = c_jj / (det t) of the unscaled matrix
            rx = axis_range_ellipsoid(mx, sigma * wp.sqrt(c00 / det / t), o[0], v[0], n[0])
            ry = axis_range_ellipsoid(my, sigma * wp.sqrt(c11 / det / t), o[1], v[1], n[1])
            rz = axis_range_ellipsoid(mz, sigma * wp.sqrt(c22 / det / t), o[2], v[2], n[2])
    sx = wp.max(rx[1] - rx[0] + 1, 0)
    sy = wp.max(ry[1] - ry[0] + 1, 0)
    sz = wp.max(rz[1] - rz[0] + 1, 0)
    box[i, 0] = rx[0]
    box[i, 1] = ry[0]
    box[i, 2] = rz[0]
    box[i, 3] = sx
    box[i, 4] = sy
    box[i, 5] = sz
    count = wp.int64(sx) * wp.int64(sy) * wp.int64(sz)
    chunks[i] = (count + wp.int64(chunk_size - 1)) / wp.int64(chunk_size)


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        register(support_kernel, scalar,
                 {"means": a2, "inv_cov": a2, "cube_radius": a2, "sigma": scalar, "grid": GRIDS[scalar]})

_register_overloads()
