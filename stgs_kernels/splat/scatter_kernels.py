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
from ..constants import LOG_CLAMP
from ..grid_kernels import GRIDS, cell_centre, cell_index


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
    """Index, in the Gaussian's box (z fastest), of the first voxel of ``chunk``, a chunk of ``gaussian``."""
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
    """The grid voxel of ``cell``, a cell of Gaussian ``n``'s box counted from its first cell."""
    return wp.vec3i(box[n, 0] + cell[0], box[n, 1] + cell[1], box[n, 2] + cell[2])


@wp.func
def centre_minus(grid: Any, g: wp.vec3i, mx: Any, my: Any, mz: Any):
    """Voxel centre of grid cell ``g`` minus the mean."""
    return cell_centre(grid, 0, g[0]) - mx, cell_centre(grid, 1, g[1]) - my, cell_centre(grid, 2, g[2]) - mz


@wp.func
def quadratic_form(a0: Any, a1: Any, a2: Any, a3: Any, a4: Any, a5: Any, dx: Any, dy: Any, dz: Any):
    """``d^T S d`` for d = (dx, dy, dz) and the symmetric S whose upper triangle, row by row, is a0 a1 a2 / a3 a4
    / a5 (the layout of an inverse covariance row)."""
    two = type(dx)(2.0)
    return a0 * dx * dx + a3 * dy * dy + a5 * dz * dz + two * (a1 * dx * dy + a2 * dx * dz + a4 * dy * dz)


@wp.func
def mahalanobis(inv_cov: wp.array2d(dtype=Any), n: int, dx: Any, dy: Any, dz: Any):
    """The squared Mahalanobis distance of (dx, dy, dz) under Gaussian n's inverse covariance row."""
    return quadratic_form(inv_cov[n, 0], inv_cov[n, 1], inv_cov[n, 2], inv_cov[n, 3], inv_cov[n, 4], inv_cov[n, 5],
                          dx, dy, dz)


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
    n_chan = lin.shape[2]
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


@wp.func
def quadratic_form_grads(dq: Any, dx: Any, dy: Any, dz: Any, adx: Any, ady: Any, adz: Any):
    """The gradients of the mean and of the inverse covariance's entries ``(xx, xy, xz, yy, yz, zz)`` of one
    voxel from ``dq = dL/dq``, ``q = d^T A d`` with ``d = x - m`` and ``A d = (adx, ady, adz)``."""
    two = type(dq)(2.0)
    dm = wp.vector(-two * dq * adx, -two * dq * ady, -two * dq * adz)
    da = wp.vector(dq * dx * dx, two * dq * dx * dy, two * dq * dx * dz, dq * dy * dy, two * dq * dy * dz,
                   dq * dz * dz)
    return dm, da


@wp.func
def voxel_gaussian(grid: Any, at: wp.vec3i, mx: Any, my: Any, mz: Any, a00: Any, a01: Any, a02: Any, a11: Any,
                   a12: Any, a22: Any):
    """At the centre of voxel ``at``: its offset ``d = (dx, dy, dz)`` from the mean, ``A d = (adx, ady, adz)`` (``A``
    the inverse covariance's entries ``(xx, xy, xz, yy, yz, zz)``) and the Gaussian's value
    ``g = exp(-d^T A d / 2)``."""
    dx, dy, dz = centre_minus(grid, at, mx, my, mz)
    adx = a00 * dx + a01 * dy + a02 * dz
    ady = a01 * dx + a11 * dy + a12 * dz
    adz = a02 * dx + a12 * dy + a22 * dz
    g = wp.exp(type(dx)(-0.5) * (dx * adx + dy * ady + dz * adz))
    return dx, dy, dz, adx, ady, adz, g


@wp.func
def voxel_geometry_grads(dg: Any, g: Any, o: Any, with_log: int, grad_log: wp.array2d(dtype=Any), b: int, v: int,
                         dx: Any, dy: Any, dz: Any, adx: Any, ady: Any, adz: Any):
    """One voxel's gradients of the mean, of the inverse covariance's entries and of the geometry opacity ``o``
    (returned in that order) from ``dg``, the features' part of ``dL/dg``, and with ``with_log`` the
    log-transmittance's gradient ``grad_log[b, v]`` (through ``log(1 - o g)``, where that is above the clamp);
    ``voxel_gaussian``'s values for the rest."""
    d = dg
    go = type(g)(0.0)
    if with_log != 0:
        t = type(g)(1.0) - o * g
        if t > type(g)(LOG_CLAMP):
            gl = grad_log[b, v] / t
            d = d - gl * o
            go = -gl * g
    dm, da = quadratic_form_grads(type(g)(-0.5) * g * d, dx, dy, dz, adx, ady, adz)
    return dm, da, go


@wp.func
def add_geometry_grads(grad_means: wp.array2d(dtype=Any), grad_inv_cov: wp.array2d(dtype=Any),
                       grad_geo_opacity: wp.array(dtype=Any), n: int, gm: Any, gi: Any, go: Any, with_log: int):
    """Add one chunk's sums of the mean's, the inverse covariance's and (``with_log``) the geometry opacity's
    gradients to Gaussian n's."""
    for j in range(3):
        wp.atomic_add(grad_means, n, j, gm[j])
    for j in range(6):
        wp.atomic_add(grad_inv_cov, n, j, gi[j])
    if with_log != 0:
        wp.atomic_add(grad_geo_opacity, n, go)


@wp.kernel(enable_backward=False)
def splat_backward_geometry_kernel(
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
    """Gradients of mean, inverse covariance and geometry opacity, one chunk per work item, for the
    ``C = grad_lin.shape[2]`` channels (``feats [N, >= C]``).

    Sums are kept in registers over the chunk and added once per chunk. The feature gradient: added per voxel
    here with ``fuse_feature_grad`` (the serial CPU, whose adds are plain); else left to
    ``splat_backward_feature_kernel``'s thread per (chunk, channel). ``backward_kernels.py`` has the one-pass
    kernels that sum it in registers too, for up to 24 channels. Thread i is ``wp.tid() + first`` of
    ``num_threads`` (the CPU runs its threads at once, one launch each).
    """
    tid = wp.tid() + first
    n_gauss = means.shape[0]
    n_chan = grad_lin.shape[2]
    zero = type(grid.voxel[0])(0.0)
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
        go = zero
        gm = wp.vector(dtype=type(zero), length=3)
        gi = wp.vector(dtype=type(zero), length=6)
        for _k in range(first, last):
            at = grid_cell(box, n, cell)
            dx, dy, dz, adx, ady, adz, g = voxel_gaussian(grid, at, mx, my, mz, a00, a01, a02, a11, a12, a22)
            v = cell_index(grid, at[0], at[1], at[2])
            dg = zero
            for c in range(n_chan):
                gc = grad_lin[b, v, c]
                dg += gc * feats[n, c]
                if fuse_feature_grad != 0:
                    wp.atomic_add(grad_feats, n, c, g * gc)
            dm, da, dgo = voxel_geometry_grads(dg, g, o, with_log, grad_log, b, v, dx, dy, dz, adx, ady, adz)
            gm = gm + dm
            gi = gi + da
            go = go + dgo
            cell = next_cell(cell, sy, sz)
        add_geometry_grads(grad_means, grad_inv_cov, grad_geo_opacity, n, gm, gi, go, with_log)
        chunk += wp.int64(num_threads)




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
    n_chan = grad_lin.shape[2]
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


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        a3 = wp.array3d(dtype=scalar)
        coords = {"grid": GRIDS[scalar]}
        register(splat_forward_kernel, scalar,
                 {"means": a2, "inv_cov": a2, "feats": a2, "geo_opacity": a1, "lin": a3, "log_t": a2, **coords})
        register(splat_backward_geometry_kernel, scalar,
                 {"means": a2, "inv_cov": a2, "feats": a2, "geo_opacity": a1, "grad_lin": a3, "grad_log": a2,
                  "grad_means": a2, "grad_inv_cov": a2, "grad_feats": a2, "grad_geo_opacity": a1, **coords})
        register(splat_backward_feature_kernel, scalar,
                 {"means": a2, "inv_cov": a2, "grad_lin": a3, "grad_feats": a2, **coords})

_register_overloads()
