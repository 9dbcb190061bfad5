"""Warp kernels of the splatting backward in one pass: every gradient of a chunk summed in registers from rows
read as vectors.

A chunk (``scatter_kernels.py``: up to ``chunk_size`` consecutive voxels of one Gaussian's box) is walked once,
and for each voxel ``v`` of it, with ``g = g_n(v)`` and the output gradient's row ``G_v`` (``grad_lin[b, v]``):
``dL/dF[n] += g G_v``, ``dL/dg = G_v . F[n] (- grad_log[b, v] o / (1 - o g))``, and from that the mean's, the
inverse covariance's and the geometry opacity's gradients; each sum is added once per chunk with atomics.

The rows hold the kernel's width of channels (4, 20 or 24, the weights' blocks of ``gather_kernels.gather_block``):
the weights are stored padded with zeros to that width (``custom_ops.weight_width``) and the output gradient is
handed padded the same way, both read as 4-vectors; the Gaussian's mean, inverse covariance and box are read as
one 3-, 6- and 6-vector. Each scalar is then one load at a fixed offset from its row's address, where a scalar
array's index costs a multiply by its run-time stride per channel, and on CUDA each float32 4-vector is one
16-byte load (Warp widens the loads of 16-byte elements of an aligned array): each thread walks voxels of its
own, so its row reads share no cache sectors with its warp's other threads, and a quarter of the loads is a
quarter of the L1 traffic. The padded channels are zero in both rows, so they add nothing; their gradients are
not stored.

On the GPU the padded rows of the output gradient and the zeroed sums the kernels add into come from one launch
of ``backward_inputs_kernel``.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..grid_kernels import GRIDS, cell_index
from .gather_kernels import BOX, GATHER_BLOCK, GATHER_BLOCK_20, GATHER_WIDE_BLOCK
from .scatter_kernels import (
    add_geometry_grads,
    chunk_first_voxel,
    find_gaussian,
    next_cell,
    voxel_gaussian,
    voxel_geometry_grads,
)


def _splat_backward_rows_kernel(width: int, name: str, max_registers: int | None = None):
    """The one-pass backward for rows of ``width`` channels (a compile-time width); ``max_registers`` caps the
    registers of a thread on CUDA (``benchmarks/variants.py``' A/B)."""

    def splat_backward_rows(
        means: wp.array2d(dtype=Any),
        inv_cov: wp.array2d(dtype=Any),
        feats: wp.array2d(dtype=Any),
        geo_opacity: wp.array(dtype=Any),
        box: wp.array2d(dtype=Any),
        chunk_end: wp.array(dtype=wp.int64),
        grad_lin: wp.array3d(dtype=Any),
        grad_log: wp.array2d(dtype=Any),
        gaussians_per_batch: int,
        grid: Any,
        chunk_size: int,
        with_log: int,
        channels: int,
        num_threads: int,
        first: int,
        grad_means: wp.array2d(dtype=Any),
        grad_inv_cov: wp.array2d(dtype=Any),
        grad_feats: wp.array2d(dtype=Any),
        grad_geo_opacity: wp.array(dtype=Any),
    ):
        """Gradients of mean, inverse covariance, weights (their first ``channels`` channels) and geometry
        opacity, one chunk per work item: ``means [N, 1]`` 3-vectors, ``inv_cov [N, 1]`` 6-vectors, ``box [N, 1]``
        int32 6-vectors, ``feats [N, width / 4]`` and ``grad_lin [B, V, width / 4]`` 4-vectors (zero past the
        channels);
        ``grad_feats [N, >= channels]`` scalars. Thread i is ``wp.tid() + first`` of ``num_threads``."""
        tid = wp.tid() + first
        n_gauss = means.shape[0]
        zero = type(grid.voxel[0])(0.0)
        total = chunk_end[n_gauss - 1]
        chunk = wp.int64(tid)
        while chunk < total:
            n = find_gaussian(chunk_end, chunk, n_gauss)
            bx = box[n, 0]
            sy = bx[4]
            sz = bx[5]
            start = chunk_first_voxel(chunk_end, n, chunk, chunk_size)
            stop = wp.min(start + chunk_size, bx[3] * sy * sz)
            cell = wp.vec3i(start / (sz * sy), (start / sz) % sy, start % sz)
            b = n / gaussians_per_batch
            m = means[n, 0]
            a = inv_cov[n, 0]
            o = geo_opacity[n]
            go = zero
            gm = wp.vector(dtype=type(zero), length=3)
            gi = wp.vector(dtype=type(zero), length=6)
            acc = wp.vector(dtype=type(zero), length=wp.static(width))
            for _k in range(start, stop):
                at = wp.vec3i(bx[0] + cell[0], bx[1] + cell[1], bx[2] + cell[2])
                dx, dy, dz, adx, ady, adz, g = voxel_gaussian(grid, at, m[0], m[1], m[2], a[0], a[1], a[2], a[3], a[4],
                                                              a[5])
                v = cell_index(grid, at[0], at[1], at[2])
                dg = zero
                for qd in range(wp.static(width // 4)):
                    row = grad_lin[b, v, qd]
                    dg += wp.dot(row, feats[n, qd])
                    for j in range(4):
                        acc[qd * 4 + j] = acc[qd * 4 + j] + g * row[j]
                dm, da, dgo = voxel_geometry_grads(dg, g, o, with_log, grad_log, b, v, dx, dy, dz, adx, ady, adz)
                gm = gm + dm
                gi = gi + da
                go = go + dgo
                cell = next_cell(cell, sy, sz)
            add_geometry_grads(grad_means, grad_inv_cov, grad_geo_opacity, n, gm, gi, go, with_log)
            for j in range(wp.static(width)):
                if j < channels:
                    wp.atomic_add(grad_feats, n, j, acc[j])
            chunk += wp.int64(num_threads)

    options = {} if max_registers is None else {"cuda_max_registers": max_registers}
    return wp.kernel(splat_backward_rows, enable_backward=False, name=name, **options)


@wp.kernel(enable_backward=False)
def backward_inputs_kernel(
    grad_lin: wp.array3d(dtype=Any),
    rows: wp.array2d(dtype=Any),
    zeros_a: wp.array(dtype=Any),
    zeros_b: wp.array(dtype=Any),
):
    """What the backward kernels start from, in one launch: ``rows [B V, P / 4]`` 4-vectors (unless it is empty),
    the output gradient ``grad_lin [B, V, C]`` (any strides, ``C <= P``) as contiguous rows padded with zeros to
    ``P``, and ``zeros_a``, ``zeros_b`` (flat) zeroed, the sums the kernels add into. Thread i stores 4-vector i of
    ``rows`` (row-major: neighbouring threads store neighbouring 16 bytes) and element i of each of the others;
    the launch has as many threads as the largest of them has elements (fewer than 2^31)."""
    i = wp.tid()
    quads = rows.shape[1]
    if i < rows.shape[0] * quads:
        r = i / quads
        c = (i - r * quads) * 4
        voxels = grad_lin.shape[1]
        b = r / voxels
        v = r - b * voxels
        channels = grad_lin.shape[2]
        value = type(rows[0, 0])()
        for k in range(4):
            if c + k < channels:
                value[k] = grad_lin[b, v, c + k]
        rows[r, c / 4] = value
    if i < zeros_a.shape[0]:
        zeros_a[i] = zeros_a.dtype(0.0)
    if i < zeros_b.shape[0]:
        zeros_b[i] = zeros_b.dtype(0.0)


splat_backward_rows_kernel = _splat_backward_rows_kernel(GATHER_BLOCK, "splat_backward_rows_kernel")
splat_backward_20_kernel = _splat_backward_rows_kernel(GATHER_BLOCK_20, "splat_backward_20_kernel")
splat_backward_wide_kernel = _splat_backward_rows_kernel(GATHER_WIDE_BLOCK, "splat_backward_wide_kernel")
# the one-pass backward of each row width (the weights' width, ``custom_ops.weight_width``)
ROW_KERNELS = {GATHER_BLOCK: splat_backward_rows_kernel, GATHER_BLOCK_20: splat_backward_20_kernel,
               GATHER_WIDE_BLOCK: splat_backward_wide_kernel}


def register_row_kernels(kernels) -> None:
    """Instantiate row kernels of :func:`_splat_backward_rows_kernel` for float32 and float64."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        row = wp.types.vector(4, scalar)
        for kernel in kernels:
            register(kernel, scalar,
                     {"means": wp.array2d(dtype=wp.types.vector(3, scalar)),
                      "inv_cov": wp.array2d(dtype=wp.types.vector(6, scalar)), "box": wp.array2d(dtype=BOX),
                      "feats": wp.array2d(dtype=row), "geo_opacity": wp.array(dtype=scalar),
                      "grad_lin": wp.array3d(dtype=row), "grad_log": a2, "grid": GRIDS[scalar],
                      "grad_means": a2, "grad_inv_cov": a2, "grad_feats": a2,
                      "grad_geo_opacity": wp.array(dtype=scalar)})


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        register(backward_inputs_kernel, scalar,
                 {"grad_lin": wp.array3d(dtype=scalar), "rows": wp.array2d(dtype=wp.types.vector(4, scalar)),
                  "zeros_a": a1, "zeros_b": a1})
    register_row_kernels(ROW_KERNELS.values())


_register_overloads()
