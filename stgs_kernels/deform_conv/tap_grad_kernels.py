"""Warp kernel of the channels-last path's gradients in one pass (``DeformConvPlan.input_grad_atomics``): every tap
adds its share of dL/dx into the four input pixels it reads, four channels per float atomic, and sums its offsets'
and mask's gradients over its channels with a block reduction.

Layouts as in ``channels_last_kernels.py``. One block of ``wp.block_dim()`` lanes per tap (32 on the GPU: a warp);
lane l takes the 4-channel runs l, l + lanes, ... of the tap's offset group, so that a warp reads neighbouring
channels of the corners and of the columns' gradient, and adds each corner's 4 channels with one vector atomic
(``red.global.add.v4.f32`` on sm_90 and later: a quarter of the atomic operations of scalar adds). The order of the
adds varies between runs: the deterministic plan gathers the input's gradient instead
(``channels_last_kernels.gathered_input_grad_kernel``). Needs C / groups and C / offset_groups to be multiples of 4
(each run of 4 channels contiguous in the columns and 16-byte aligned in the gradient).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from .._vector_atomics import add4_snippet
from .channels_last_kernels import column, run4
from .geometry_kernels import block_tap, store_geometry_grad
from .kernels import Taps, corner_support, geometry_terms, tap_bilinear

LAUNCH_BLOCK_DIM = 32  # lanes of a tap's block on the GPU
RUN = 4  # channels per atomic

# a[b, y, x, c .. c + 3] += v: one 16-byte reduction on sm_90+, four scalar atomics on older GPUs, plain adds on the
# CPU (whose blocks run one after another)
_ADD4_SNIPPET = add4_snippet("wp::address(a, b, y, x, c)")


@wp.func_native(_ADD4_SNIPPET)
def _add4_float32(a: wp.array4d(dtype=wp.float32), b: int, y: int, x: int, c: int, v: wp.vec4f): ...


@wp.func
def add4(a: wp.array4d(dtype=wp.float32), b: int, y: int, x: int, c: int, v: wp.vec4f):
    """``a[b, y, x, c + e] += v[e]`` for e < 4, atomically (one vector atomic where the GPU has it)."""
    _add4_float32(a, b, y, x, c, v)


@wp.func
def add4(a: wp.array4d(dtype=wp.float64), b: int, y: int, x: int, c: int, v: wp.vec4d):  # noqa: F811 (overload)
    """The float64 instance: four scalar atomics (no vector atomic of doubles)."""
    for e in range(4):
        wp.atomic_add(a, b, y, x, c + e, v[e])


@wp.kernel(enable_backward=False)
def tap_grads_kernel(
    xl: wp.array4d(dtype=Any),
    offset: wp.array4d(dtype=Any),
    mask: wp.array4d(dtype=Any),
    grad_cols: wp.array3d(dtype=Any),
    t: Taps,
    conv_channels: int,
    need_input: int,
    need_geometry: int,
    first: int,
    grad_xl: wp.array4d(dtype=Any),
    grad_offset: wp.array4d(dtype=Any),
    grad_mask: wp.array4d(dtype=Any),
):
    """From dL/dcols of the chunk: with ``need_input`` adds dL/dx into ``grad_xl`` (atomically, 4 channels an
    atomic), with ``need_geometry`` stores the taps' dL/doffset and dL/dmask (only where there is a mask) by lane 0
    of the tap's block. Launched tiled, one block per (image in the chunk, output pixel, offset group, kernel
    position), kernel positions fastest; block i is ``wp.tid()``'s block + ``first``."""
    block, lane = wp.tid()
    lanes = wp.block_dim()
    bi, g, k, q = block_tap(t, block + first)
    b = t.b0 + bi
    H = xl.shape[1]
    W = xl.shape[2]
    oh, ow, w00, w01, w10, w11, m, ya, yb, xa, xb, y0, x0, ly, lx = tap_bilinear(t, offset, mask, b, g, k, q, H, W)
    top, bottom, left, right = corner_support(y0, x0, H, W, type(m)(1.0))
    z = type(m)(0.0)
    gy = z
    gx = z
    gm = z
    for r in range(lane, t.group_channels / RUN, lanes):
        c = g * t.group_channels + RUN * r
        col = column(t, c, k, conv_channels)  # the run's 4 columns are neighbours (C / groups a multiple of 4)
        gc = wp.vector(type(m)(grad_cols[bi, q, col]), type(m)(grad_cols[bi, q, col + 1]),
                       type(m)(grad_cols[bi, q, col + 2]), type(m)(grad_cols[bi, q, col + 3]))
        if need_input != 0:
            gcm = gc * m
            if w00 != z:
                add4(grad_xl, b, ya, xa, c, gcm * w00)
            if w01 != z:
                add4(grad_xl, b, ya, xb, c, gcm * w01)
            if w10 != z:
                add4(grad_xl, b, yb, xa, c, gcm * w10)
            if w11 != z:
                add4(grad_xl, b, yb, xb, c, gcm * w11)
        if need_geometry != 0:
            v00 = run4(xl, b, ya, xa, c, m) * (top * left)
            v01 = run4(xl, b, ya, xb, c, m) * (top * right)
            v10 = run4(xl, b, yb, xa, c, m) * (bottom * left)
            v11 = run4(xl, b, yb, xb, c, m) * (bottom * right)
            for e in range(RUN):
                dm, dy, dx = geometry_terms(gc[e], v00[e], v01[e], v10[e], v11[e], w00, w01, w10, w11, ly, lx)
                gm += dm
                gy += dy
                gx += dx
    if need_geometry != 0:
        store_geometry_grad(t, lane, b, g, k, oh, ow, m, gy, gx, gm, grad_offset, grad_mask, mask.shape[0])


def _register_overloads() -> None:
    """Instantiate the kernel for float32 and float64, and for float32 arithmetic on float16 / bfloat16 storage of
    the input and the columns' gradient (see ``stgs_kernels._overloads``); the input's gradient is summed in the
    compute type."""
    for scalar in SCALARS:
        a3 = wp.array3d(dtype=scalar)
        a4 = wp.array4d(dtype=scalar)
        register(tap_grads_kernel, scalar,
                 {"xl": a4, "offset": a4, "mask": a4, "grad_cols": a3, "grad_xl": a4, "grad_offset": a4,
                  "grad_mask": a4}, half_storage=("xl", "grad_cols"))


_register_overloads()
