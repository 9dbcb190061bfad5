"""Warp kernels for Gaussian-to-voxel splatting.

Work is split into *chunks*: a chunk is up to ``chunk_size`` consecutive voxels (z fastest) of one
Gaussian's support box. Every launch is a grid-stride loop over chunks whose total is read on the device
from the inclusive prefix sum of chunks per Gaussian, so nothing is sized by the sum of box volumes and no
launch waits on the host. A thread finds its Gaussian by binary search in that prefix sum.

Per-Gaussian inverse covariance ``A`` is stored as its 6 unique entries ``(xx, xy, xz, yy, yz, zz)``.
The splatting kernels compute, for voxel centre ``x`` and ``d = x - m``:
``g = exp(-q / 2)``, ``q = d^T A d``, then ``lin[b, v, c] += g * F[n, c]`` and, when ``with_log``,
``log_t[b, v] += log(1 - min(o_n g, 1 - LOG_CLAMP))``.
Every kernel is generic in the float type (float32 in production, float64 for gradient checks).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..constants import LOG_CLAMP, MAX_SCALE, QUAT_EPS
from ..grid_kernels import GRIDS, cell_centre, cell_index

SUPPORT_ELLIPSOID = 0
SUPPORT_CUBE = 1


@wp.kernel
def inverse_covariance_kernel(
    scales: wp.array2d(dtype=Any),
    rotations: wp.array2d(dtype=Any),
    min_scale: Any,
    inv_cov: wp.array2d(dtype=Any),
):
    """A = R diag(1/s^2) R^T with R from the normalised quaternion (w, x, y, z); s clamped to
    [min_scale, MAX_SCALE]."""
    i = wp.tid()
    one = type(min_scale)(1.0)
    two = type(min_scale)(2.0)
    top = type(min_scale)(MAX_SCALE)
    sx = wp.min(wp.max(scales[i, 0], min_scale), top)
    sy = wp.min(wp.max(scales[i, 1], min_scale), top)
    sz = wp.min(wp.max(scales[i, 2], min_scale), top)
    qw = rotations[i, 0]
    qx = rotations[i, 1]
    qy = rotations[i, 2]
    qz = rotations[i, 3]
    # sqrt only of a safe value: its adjoint at 0 would be infinite (0 * inf = NaN for a zero quaternion)
    norm2 = qw * qw + qx * qx + qy * qy + qz * qz
    valid = norm2 > type(min_scale)(QUAT_EPS * QUAT_EPS)
    safe = wp.sqrt(wp.where(valid, norm2, one))
    w = wp.where(valid, qw / safe, one)
    x = wp.where(valid, qx / safe, type(min_scale)(0.0))
    y = wp.where(valid, qy / safe, type(min_scale)(0.0))
    z = wp.where(valid, qz / safe, type(min_scale)(0.0))
    r00 = one - two * (y * y + z * z)
    r01 = two * (x * y - w * z)
    r02 = two * (x * z + w * y)
    r10 = two * (x * y + w * z)
    r11 = one - two * (x * x + z * z)
    r12 = two * (y * z - w * x)
    r20 = two * (x * z - w * y)
    r21 = two * (y * z + w * x)
    r22 = one - two * (x * x + y * y)
    ix = one / (sx * sx)
    iy = one / (sy * sy)
    iz = one / (sz * sz)
    inv_cov[i, 0] = r00 * r00 * ix + r01 * r01 * iy + r02 * r02 * iz
    inv_cov[i, 1] = r00 * r10 * ix + r01 * r11 * iy + r02 * r12 * iz
    inv_cov[i, 2] = r00 * r20 * ix + r01 * r21 * iy + r02 * r22 * iz
    inv_cov[i, 3] = r10 * r10 * ix + r11 * r11 * iy + r12 * r12 * iz
    inv_cov[i, 4] = r10 * r20 * ix + r11 * r21 * iy + r12 * r22 * iz
    inv_cov[i, 5] = r20 * r20 * ix + r21 * r21 * iy + r22 * r22 * iz


@wp.func
def entries_f64(inv_cov: wp.array2d(dtype=Any), i: int):
    """The 6 entries ``(xx, xy, xz, yy, yz, zz)`` of row ``i`` in float64."""
    return (wp.float64(inv_cov[i, 0]), wp.float64(inv_cov[i, 1]), wp.float64(inv_cov[i, 2]),
            wp.float64(inv_cov[i, 3]), wp.float64(inv_cov[i, 4]), wp.float64(inv_cov[i, 5]))


@wp.func
def det6(a00: wp.float64, a01: wp.float64, a02: wp.float64, a11: wp.float64, a12: wp.float64, a22: wp.float64):
    return a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)


@wp.kernel(enable_backward=False)
def sqrt_det_kernel(inv_cov: wp.array2d(dtype=Any), tiny: Any, out: wp.array(dtype=Any)):
    """``sqrt(max(det A, tiny))`` of each inverse covariance A (its 6 entries), computed in float64 whatever the
    storage: the determinant of a thin Gaussian's inverse covariance cancels, and float32 would put errors of
    cond(Sigma) * 6e-8 into it."""
    i = wp.tid()
    a00, a01, a02, a11, a12, a22 = entries_f64(inv_cov, i)
    d = det6(a00, a01, a02, a11, a12, a22)
    out[i] = type(tiny)(wp.sqrt(wp.max(d, wp.float64(tiny))))


@wp.kernel(enable_backward=False)
def sqrt_det_backward_kernel(inv_cov: wp.array2d(dtype=Any), tiny: Any, grad: wp.array(dtype=Any),
                             grad_inv_cov: wp.array2d(dtype=Any)):
    """Gradient of :func:`sqrt_det_kernel` with respect to the 6 entries (each off-diagonal entry stands for
    both of its matrix entries): ``d/da sqrt(det) = det'(a) / (2 sqrt(det))``; exactly zero where the determinant
    is clamped or not finite (a dropped Gaussian's entries may be NaN: never ``0 * NaN``)."""
    i = wp.tid()
    a00, a01, a02, a11, a12, a22 = entries_f64(inv_cov, i)
    d = det6(a00, a01, a02, a11, a12, a22)
    two = wp.float64(2.0)
    zero = wp.float64(0.0)
    g = zero
    live = d >= wp.float64(tiny) and wp.isfinite(d)
    if live:
        g = wp.float64(grad[i]) / (two * wp.sqrt(d))
    grad_inv_cov[i, 0] = type(tiny)(wp.where(live, g * (a11 * a22 - a12 * a12), zero))
    grad_inv_cov[i, 1] = type(tiny)(wp.where(live, g * two * (a12 * a02 - a01 * a22), zero))
    grad_inv_cov[i, 2] = type(tiny)(wp.where(live, g * two * (a01 * a12 - a11 * a02), zero))
    grad_inv_cov[i, 3] = type(tiny)(wp.where(live, g * (a00 * a22 - a02 * a02), zero))
    grad_inv_cov[i, 4] = type(tiny)(wp.where(live, g * two * (a01 * a02 - a00 * a12), zero))
    grad_inv_cov[i, 5] = type(tiny)(wp.where(live, g * (a00 * a11 - a01 * a01), zero))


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


@wp.kernel(enable_backward=False)
def support_kernel(
    means: wp.array2d(dtype=Any),
    inv_cov: wp.array2d(dtype=Any),
    cube_radius: wp.array(dtype=Any),
    valid: wp.array(dtype=wp.bool),
    support: int,
    sigma: Any,
    min_cube_voxels: int,
    grid: Any,
    chunk_size: int,
    box: wp.array2d(dtype=wp.int32),
    chunks: wp.array(dtype=wp.int64),
):
    """Support box (first index and size per axis) and chunk count of each Gaussian.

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
            rad = cube_radius[i] * sigma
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


@wp.func
def find_gaussian(chunk_end: wp.array(dtype=wp.int64), chunk: wp.int64, n: int):
    """Index of the Gaussian owning ``chunk``: the first i with chunk_end[i] > chunk."""
    lo = int(0)
    hi = n - 1
    while lo < hi:
        mid = (lo + hi) / 2
        if chunk_end[mid] > chunk:
            hi = mid
        else:
            lo = mid + 1
    return lo


@wp.func
def chunk_first_voxel(chunk_end: wp.array(dtype=wp.int64), gaussian: int, chunk: wp.int64, chunk_size: int):
    start = wp.int64(0)
    if gaussian > 0:
        start = chunk_end[gaussian - 1]
    return int(chunk - start) * chunk_size


@wp.func
def chunk_span(chunk_end: wp.array(dtype=wp.int64), box: wp.array2d(dtype=wp.int32), chunk: wp.int64,
               n_gauss: int, chunk_size: int):
    """Gaussian of ``chunk``, its first and one-past-last voxel (linear, z fastest) and the first cell."""
    n = find_gaussian(chunk_end, chunk, n_gauss)
    sy = box[n, 4]
    sz = box[n, 5]
    first = chunk_first_voxel(chunk_end, n, chunk, chunk_size)
    last = wp.min(first + chunk_size, box[n, 3] * sy * sz)
    return n, first, last, wp.vec3i(first / (sz * sy), (first / sz) % sy, first % sz)


@wp.func
def next_cell(cell: wp.vec3i, sy: int, sz: int):
    """The next cell of a box in z-fastest order."""
    c = wp.vec3i(cell[0], cell[1], cell[2] + 1)
    if c[2] == sz:
        c = wp.vec3i(c[0], c[1] + 1, 0)
        if c[1] == sy:
            c = wp.vec3i(c[0] + 1, 0, 0)
    return c


@wp.func
def grid_cell(box: wp.array2d(dtype=wp.int32), n: int, cell: wp.vec3i):
    return wp.vec3i(box[n, 0] + cell[0], box[n, 1] + cell[1], box[n, 2] + cell[2])


@wp.func
def centre_minus(grid: Any, g: wp.vec3i, mx: Any, my: Any, mz: Any):
    """Voxel centre of grid cell ``g`` minus the mean."""
    return cell_centre(grid, 0, g[0]) - mx, cell_centre(grid, 1, g[1]) - my, cell_centre(grid, 2, g[2]) - mz


@wp.func
def mahalanobis(inv_cov: wp.array2d(dtype=Any), n: int, dx: Any, dy: Any, dz: Any):
    two = type(dx)(2.0)
    return (
        inv_cov[n, 0] * dx * dx
        + inv_cov[n, 3] * dy * dy
        + inv_cov[n, 5] * dz * dz
        + two * (inv_cov[n, 1] * dx * dy + inv_cov[n, 2] * dx * dz + inv_cov[n, 4] * dy * dz)
    )


@wp.kernel(enable_backward=False)
def splat_forward_kernel(
    means: wp.array2d(dtype=Any),
    inv_cov: wp.array2d(dtype=Any),
    feats: wp.array2d(dtype=Any),
    geo_opacity: wp.array(dtype=Any),
    box: wp.array2d(dtype=wp.int32),
    chunk_end: wp.array(dtype=wp.int64),
    gaussians_per_batch: int,
    grid: Any,
    chunk_size: int,
    channel_groups: int,
    with_log: int,
    num_threads: int,
    first: int,
    lin: wp.array3d(dtype=Any),
    log_t: wp.array2d(dtype=Any),
):
    """Scatter ``g * F`` (and the log-transmittance) of every chunk into the grid with atomics.

    Work item = (chunk, channel group); a group handles channels ``c = group, group + channel_groups, ...``
    so that neighbouring threads of one chunk write neighbouring channels. Thread i is ``wp.tid() + first`` of
    ``num_threads``.
    """
    tid = wp.tid() + first
    n_gauss = means.shape[0]
    n_chan = feats.shape[1]
    half = type(grid.voxel[0])(0.5)
    one = type(grid.voxel[0])(1.0)
    total = chunk_end[n_gauss - 1] * wp.int64(channel_groups)
    item = wp.int64(tid)
    while item < total:
        chunk = item / wp.int64(channel_groups)
        group = int(item - chunk * wp.int64(channel_groups))
        n, first, last, cell = chunk_span(chunk_end, box, chunk, n_gauss, chunk_size)
        b = n / gaussians_per_batch
        sy = box[n, 4]
        sz = box[n, 5]
        mx = means[n, 0]
        my = means[n, 1]
        mz = means[n, 2]
        o = geo_opacity[n]
        for _k in range(first, last):
            at = grid_cell(box, n, cell)
            dx, dy, dz = centre_minus(grid, at, mx, my, mz)
            v = cell_index(grid, at[0], at[1], at[2])
            g = wp.exp(-half * mahalanobis(inv_cov, n, dx, dy, dz))
            c = group
            while c < n_chan:
                wp.atomic_add(lin, b, v, c, g * feats[n, c])
                c += channel_groups
            if with_log != 0 and group == 0:
                t = wp.max(one - o * g, type(grid.voxel[0])(LOG_CLAMP))
                wp.atomic_add(log_t, b, v, wp.log(t))
            cell = next_cell(cell, sy, sz)
        item += wp.int64(num_threads)


def _splat_backward_geometry_kernel(feature_block: int, name: str):
    """The geometry backward kernel; ``feature_block`` > 0 (a compile-time width, at least the channel count)
    also sums the feature gradient in that many registers per chunk and adds it once per chunk and channel:
    ``splat_backward_geometry_kernel`` (0) and ``splat_backward_wide_kernel`` (24, GaussianFormer's 18
    channels)."""

    def splat_backward_geometry(
        means: wp.array2d(dtype=Any),
        inv_cov: wp.array2d(dtype=Any),
        feats: wp.array2d(dtype=Any),
        geo_opacity: wp.array(dtype=Any),
        box: wp.array2d(dtype=wp.int32),
        chunk_end: wp.array(dtype=wp.int64),
        grad_lin: wp.array3d(dtype=Any),
        grad_log: wp.array2d(dtype=Any),
        gaussians_per_batch: int,
        grid: Any,
        chunk_size: int,
        with_log: int,
        fuse_feature_grad: int,
        num_threads: int,
        first: int,
        grad_means: wp.array2d(dtype=Any),
        grad_inv_cov: wp.array2d(dtype=Any),
        grad_feats: wp.array2d(dtype=Any),
        grad_geo_opacity: wp.array(dtype=Any),
    ):
        """Gradients of mean, inverse covariance and geometry opacity, one chunk per work item.

        Sums are kept in registers over the chunk and added once per chunk. The feature gradient: in registers
        here too where ``feature_block`` > 0; else added per voxel here with ``fuse_feature_grad`` (the serial
        CPU, whose adds are plain); else left to ``splat_backward_feature_kernel``'s thread per (chunk, channel).
        Thread i is ``wp.tid() + first`` of ``num_threads`` (the CPU runs its threads at once, one launch each).
        """
        tid = wp.tid() + first
        n_gauss = means.shape[0]
        n_chan = feats.shape[1]
        zero = type(grid.voxel[0])(0.0)
        half = type(grid.voxel[0])(0.5)
        one = type(grid.voxel[0])(1.0)
        two = type(grid.voxel[0])(2.0)
        total = chunk_end[n_gauss - 1]
        chunk = wp.int64(tid)
        while chunk < total:
            n, first, last, cell = chunk_span(chunk_end, box, chunk, n_gauss, chunk_size)
            b = n / gaussians_per_batch
            sy = box[n, 4]
            sz = box[n, 5]
            mx = means[n, 0]
            my = means[n, 1]
            mz = means[n, 2]
            a00 = inv_cov[n, 0]
            a01 = inv_cov[n, 1]
            a02 = inv_cov[n, 2]
            a11 = inv_cov[n, 3]
            a12 = inv_cov[n, 4]
            a22 = inv_cov[n, 5]
            o = geo_opacity[n]
            gmx = zero
            gmy = zero
            gmz = zero
            g00 = zero
            g01 = zero
            g02 = zero
            g11 = zero
            g12 = zero
            g22 = zero
            go = zero
            acc = wp.vector(dtype=type(zero), length=wp.static(max(feature_block, 1)))
            for _k in range(first, last):
                at = grid_cell(box, n, cell)
                dx, dy, dz = centre_minus(grid, at, mx, my, mz)
                v = cell_index(grid, at[0], at[1], at[2])
                adx = a00 * dx + a01 * dy + a02 * dz
                ady = a01 * dx + a11 * dy + a12 * dz
                adz = a02 * dx + a12 * dy + a22 * dz
                g = wp.exp(-half * (dx * adx + dy * ady + dz * adz))
                dg = zero
                if wp.static(feature_block > 0):
                    for j in range(wp.static(max(feature_block, 1))):
                        if j < n_chan:
                            gc = grad_lin[b, v, j]
                            dg += gc * feats[n, j]
                            acc[j] = acc[j] + g * gc
                else:
                    for c in range(n_chan):
                        gc = grad_lin[b, v, c]
                        dg += gc * feats[n, c]
                        if fuse_feature_grad != 0:
                            wp.atomic_add(grad_feats, n, c, g * gc)
                if with_log != 0:
                    t = one - o * g
                    if t > type(grid.voxel[0])(LOG_CLAMP):
                        gl = grad_log[b, v] / t
                        dg -= gl * o
                        go -= gl * g
                # dL/dq = -g/2 dL/dg; q = d^T A d with d = x - m
                dq = -half * g * dg
                gmx -= two * dq * adx
                gmy -= two * dq * ady
                gmz -= two * dq * adz
                g00 += dq * dx * dx
                g01 += two * dq * dx * dy
                g02 += two * dq * dx * dz
                g11 += dq * dy * dy
                g12 += two * dq * dy * dz
                g22 += dq * dz * dz
                cell = next_cell(cell, sy, sz)
            wp.atomic_add(grad_means, n, 0, gmx)
            wp.atomic_add(grad_means, n, 1, gmy)
            wp.atomic_add(grad_means, n, 2, gmz)
            wp.atomic_add(grad_inv_cov, n, 0, g00)
            wp.atomic_add(grad_inv_cov, n, 1, g01)
            wp.atomic_add(grad_inv_cov, n, 2, g02)
            wp.atomic_add(grad_inv_cov, n, 3, g11)
            wp.atomic_add(grad_inv_cov, n, 4, g12)
            wp.atomic_add(grad_inv_cov, n, 5, g22)
            if with_log != 0:
                wp.atomic_add(grad_geo_opacity, n, go)
            if wp.static(feature_block > 0):
                for j in range(wp.static(max(feature_block, 1))):
                    if j < n_chan:
                        wp.atomic_add(grad_feats, n, j, acc[j])
            chunk += wp.int64(num_threads)

    return wp.kernel(splat_backward_geometry, enable_backward=False, name=name)


BACKWARD_WIDE_BLOCK = 24
splat_backward_geometry_kernel = _splat_backward_geometry_kernel(0, "splat_backward_geometry_kernel")
splat_backward_wide_kernel = _splat_backward_geometry_kernel(BACKWARD_WIDE_BLOCK, "splat_backward_wide_kernel")



@wp.kernel(enable_backward=False)
def splat_backward_feature_kernel(
    means: wp.array2d(dtype=Any),
    inv_cov: wp.array2d(dtype=Any),
    box: wp.array2d(dtype=wp.int32),
    chunk_end: wp.array(dtype=wp.int64),
    grad_lin: wp.array3d(dtype=Any),
    gaussians_per_batch: int,
    grid: Any,
    chunk_size: int,
    num_threads: int,
    first: int,
    grad_feats: wp.array2d(dtype=Any),
):
    """dL/dF[n, c] = sum over the support of g * dL/dlin[v, c]; work item = (chunk, channel); thread i is
    ``wp.tid() + first`` of ``num_threads``."""
    tid = wp.tid() + first
    n_gauss = means.shape[0]
    n_chan = grad_feats.shape[1]
    half = type(grid.voxel[0])(0.5)
    total = chunk_end[n_gauss - 1] * wp.int64(n_chan)
    item = wp.int64(tid)
    while item < total:
        chunk = item / wp.int64(n_chan)
        c = int(item - chunk * wp.int64(n_chan))
        n, first, last, cell = chunk_span(chunk_end, box, chunk, n_gauss, chunk_size)
        b = n / gaussians_per_batch
        sy = box[n, 4]
        sz = box[n, 5]
        mx = means[n, 0]
        my = means[n, 1]
        mz = means[n, 2]
        acc = type(grid.voxel[0])(0.0)
        for _k in range(first, last):
            at = grid_cell(box, n, cell)
            dx, dy, dz = centre_minus(grid, at, mx, my, mz)
            v = cell_index(grid, at[0], at[1], at[2])
            g = wp.exp(-half * mahalanobis(inv_cov, n, dx, dy, dz))
            acc += g * grad_lin[b, v, c]
            cell = next_cell(cell, sy, sz)
        wp.atomic_add(grad_feats, n, c, acc)
        item += wp.int64(num_threads)


@wp.kernel(enable_backward=False)
def probabilistic_finish_kernel(
    lin: wp.array2d(dtype=Any),
    log_t: wp.array(dtype=Any),
    eps: Any,
    fallback: wp.array(dtype=Any),
    per_thread: int,
    first: int,
    occupancy: wp.array(dtype=Any),
    semantics: wp.array2d(dtype=Any),
):
    """The probabilistic mode's outputs from a voxel's sums (``lin`` rows ``(sum p c, sum p, sum g)``):
    ``occupancy = 1 - exp(log_t)``, ``semantics = (sum p c) / sum p`` where ``sum p > eps``, else ``fallback``
    (``[C]``), or ``1 / C`` where ``fallback`` is empty. Thread ``tid`` -> (voxel, block of ``per_thread``
    channels), the block fastest: with one channel per thread (the GPU) neighbouring threads read and write
    neighbouring elements of a voxel's row; with all C (the CPU) a thread does its whole voxel. The
    thread of each voxel's first block writes its occupancy. Thread i is ``wp.tid() + first``."""
    tid = wp.tid() + first
    n_chan = semantics.shape[1]
    blocks = (n_chan + per_thread - 1) / per_thread
    v = tid / blocks
    c0 = (tid - v * blocks) * per_thread
    c1 = wp.min(c0 + per_thread, n_chan)
    one = type(eps)(1.0)
    if c0 == 0:
        occupancy[v] = one - wp.exp(log_t[v])
    den = lin[v, n_chan]
    if den > eps:
        inv = one / den
        for c in range(c0, c1):
            semantics[v, c] = lin[v, c] * inv
    elif fallback.shape[0] > 0:
        for c in range(c0, c1):
            semantics[v, c] = fallback[c]
    else:
        uniform = one / type(eps)(n_chan)
        for c in range(c0, c1):
            semantics[v, c] = uniform


@wp.kernel(enable_backward=False)
def probabilistic_finish_backward_kernel(
    lin: wp.array2d(dtype=Any),
    log_t: wp.array(dtype=Any),
    eps: Any,
    grad_occupancy: wp.array(dtype=Any),
    grad_semantics: wp.array2d(dtype=Any),
    first: int,
    grad_lin: wp.array2d(dtype=Any),
    grad_log_t: wp.array(dtype=Any),
):
    """Gradient of :func:`probabilistic_finish_kernel`: ``d log_t = -exp(log_t) d occupancy``; where
    ``sum p > eps``, ``d (sum p c) = d semantics / sum p`` and ``d sum p = -sum_c d semantics_c (sum p c) /
    (sum p)^2``; zero elsewhere and for the ``sum g`` channel. A thread per voxel, voxel ``wp.tid() + first``."""
    v = wp.tid() + first
    n_chan = grad_semantics.shape[1]
    zero = type(eps)(0.0)
    one = type(eps)(1.0)
    grad_log_t[v] = -wp.exp(log_t[v]) * grad_occupancy[v]
    den = lin[v, n_chan]
    gden = zero
    if den > eps:
        inv = one / den
        for c in range(n_chan):
            g = grad_semantics[v, c] * inv
            grad_lin[v, c] = g
            gden -= g * lin[v, c]
        gden *= inv
    else:
        for c in range(n_chan):
            grad_lin[v, c] = zero
    grad_lin[v, n_chan] = gden
    grad_lin[v, n_chan + 1] = zero


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""

    def overload(kernel, types):
        register(kernel, scalar, types)

    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        a3 = wp.array3d(dtype=scalar)
        overload(inverse_covariance_kernel, {"scales": a2, "rotations": a2, "min_scale": scalar, "inv_cov": a2})
        overload(sqrt_det_kernel, {"inv_cov": a2, "tiny": scalar, "out": a1})
        overload(probabilistic_finish_kernel,
                 {"lin": a2, "log_t": a1, "eps": scalar, "fallback": a1, "per_thread": int, "occupancy": a1,
                  "semantics": a2})
        overload(probabilistic_finish_backward_kernel,
                 {"lin": a2, "log_t": a1, "eps": scalar, "grad_occupancy": a1, "grad_semantics": a2, "grad_lin": a2,
                  "grad_log_t": a1})
        overload(sqrt_det_backward_kernel, {"inv_cov": a2, "tiny": scalar, "grad": a1, "grad_inv_cov": a2})
        coords = {"grid": GRIDS[scalar]}
        overload(
            support_kernel,
            {"means": a2, "inv_cov": a2, "cube_radius": a1, "sigma": scalar, **coords},
        )
        overload(
            splat_forward_kernel,
            {"means": a2, "inv_cov": a2, "feats": a2, "geo_opacity": a1, "lin": a3, "log_t": a2, **coords},
        )
        for kernel in (splat_backward_geometry_kernel, splat_backward_wide_kernel):
            overload(
                kernel,
                {
                    "means": a2,
                    "inv_cov": a2,
                    "feats": a2,
                    "geo_opacity": a1,
                    "grad_lin": a3,
                    "grad_log": a2,
                    "grad_means": a2,
                    "grad_inv_cov": a2,
                    "grad_feats": a2,
                    "grad_geo_opacity": a1,
                    **coords,
                },
            )
        overload(
            splat_backward_feature_kernel,
            {"means": a2, "inv_cov": a2, "grad_lin": a3, "grad_feats": a2, **coords},
        )


_register_overloads()
