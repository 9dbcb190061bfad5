"""Warp kernels of the deformable convolution's channels-last path (``DeformConvPlan.channels_last``, the GPU's):
the columns with channels fastest, and the input's gradient gathered per input pixel from the taps' corners
sorted by the pixel they read, with no float atomics.

Taps and their geometry as in ``kernels.py``. Layouts:
  xl      [B, H, W, C]          the input, channels last (a copy)
  cols    [nb, n, C k^2]        the columns of images b0 .. b0 + nb - 1 and output pixels p0 .. p0 + n - 1: row
                                q = p - p0, column ``column(c, k) = ((c / Cg) k^2 + k) Cg + c % Cg`` for channel c
                                of convolution group c / Cg (Cg = C / groups) at kernel position k (each group's
                                columns contiguous, its rows of the weight ordered (k, channel))
  grad_xl [B, H, W, C]          the input's gradient, channels last
A GPU thread takes one channel of one tap (or of one input pixel), channels fastest: a warp's threads read and
write neighbouring channels of one tap's corners, in one line each, and share its location and weights.
``x``, ``cols`` and the columns' gradient may be stored in float16 / bfloat16 with float32 arithmetic.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from .kernels import Taps, tap_bilinear


@wp.func
def column(t: Taps, c: int, k: int, conv_channels: int):
    """The column of channel ``c`` at kernel position ``k`` (``conv_channels`` = C / groups)."""
    group = c / conv_channels
    return (group * (t.kh * t.kw) + k) * conv_channels + c - group * conv_channels


@wp.func
def run4(a: wp.array4d(dtype=Any), b: int, y: int, x: int, c: int, like: Any):
    """``a[b, y, x, c .. c + 3]`` as a 4-vector of ``like``'s type."""
    return wp.vector(type(like)(a[b, y, x, c]), type(like)(a[b, y, x, c + 1]), type(like)(a[b, y, x, c + 2]),
                     type(like)(a[b, y, x, c + 3]))


@wp.kernel(enable_backward=False)
def channels_last_columns_kernel(
    xl: wp.array4d(dtype=Any),
    offset: wp.array4d(dtype=Any),
    mask: wp.array4d(dtype=Any),
    t: Taps,
    conv_channels: int,
    runs: int,
    first: int,
    cols: wp.array3d(dtype=Any),
):
    """cols[b - b0, p - p0, column(c, k)] = mask * bilinear(xl[b, :, :, c], tap location): ``t.slices`` threads
    (lanes) per tap (image in the chunk, output pixel, kernel position, offset group), lanes fastest, then offset
    groups, kernel positions and pixels; lane l takes channels l, l + slices, ... of the tap's group, so that a
    warp's lanes read and write neighbouring channels while each computes the tap's location once. With ``runs``
    (C / groups and C / offset_groups multiples of 4) lane l takes the runs of 4 channels l, l + slices, ...
    instead: one column index and set of corner addresses per 4 channels. Thread i is ``wp.tid() + first``."""
    K = t.kh * t.kw
    i = wp.tid() + first
    lane = i % t.slices
    rest = i / t.slices
    g = rest % t.offset_groups
    rest = rest / t.offset_groups
    k = rest % K
    rest = rest / K
    q = rest % t.n
    bi = rest / t.n
    b = t.b0 + bi
    oh, ow, w00, w01, w10, w11, m, ya, yb, xa, xb, y0, x0, ly, lx = tap_bilinear(t, offset, mask, b, g, k, q,
                                                                                 xl.shape[1], xl.shape[2])
    w00 *= m
    w01 *= m
    w10 *= m
    w11 *= m
    if runs != 0:
        for r in range(lane, t.group_channels / 4, t.slices):
            c = g * t.group_channels + 4 * r
            v4 = (w00 * run4(xl, b, ya, xa, c, m) + w01 * run4(xl, b, ya, xb, c, m)
                  + w10 * run4(xl, b, yb, xa, c, m) + w11 * run4(xl, b, yb, xb, c, m))
            col = column(t, c, k, conv_channels)  # the run's columns are neighbours
            cols[bi, q, col] = cols.dtype(v4[0])
            cols[bi, q, col + 1] = cols.dtype(v4[1])
            cols[bi, q, col + 2] = cols.dtype(v4[2])
            cols[bi, q, col + 3] = cols.dtype(v4[3])
    else:
        for cg in range(lane, t.group_channels, t.slices):
            c1 = g * t.group_channels + cg
            v = (w00 * type(m)(xl[b, ya, xa, c1]) + w01 * type(m)(xl[b, ya, xb, c1])
                 + w10 * type(m)(xl[b, yb, xa, c1]) + w11 * type(m)(xl[b, yb, xb, c1]))
            cols[bi, q, column(t, c1, k, conv_channels)] = cols.dtype(v)


@wp.func
def entry_tap(t: Taps, tap: int):
    """Tap ``tap`` of the whole batch in the input gradient's entry order, kernel positions fastest, then output
    pixels, offset groups and images: (b, g, k, p)."""
    K = t.kh * t.kw
    P = t.n
    k = tap % K
    rest = tap / K
    p = rest % P
    rest = rest / P
    return rest / t.offset_groups, rest % t.offset_groups, k, p


@wp.kernel(enable_backward=False)
def corner_entries_kernel(
    offset: wp.array4d(dtype=Any),
    mask: wp.array4d(dtype=Any),
    t: Taps,
    height: int,
    width: int,
    first: int,
    keys: wp.array(dtype=wp.int32),
    weights: wp.array(dtype=Any),
):
    """The input gradient's entries: for every tap of the batch (``t`` spans it: ``t.b0 = t.p0 = 0``, ``t.n`` the
    output pixels of an image; thread i is tap ``wp.tid() + first`` of :func:`entry_tap`'s order) and each of its
    four corners (entry 4 tap + corner, corners in ``corner_weights``' order): the input pixel it reads,
    ``keys[e] = (b G + g) H W + y W + x``, and its bilinear weight times the mask, ``weights[e]``. A corner of weight
    zero (outside the image, or a tap outside) gets the key ``B G H W``, which sorts after every pixel's."""
    tap = wp.tid() + first
    b, g, k, p = entry_tap(t, tap)
    oh, ow, w00, w01, w10, w11, m, ya, yb, xa, xb, y0, x0, ly, lx = tap_bilinear(t, offset, mask, b, g, k, p, height,
                                                                                 width)
    none = offset.shape[0] * t.offset_groups * height * width
    plane = (b * t.offset_groups + g) * height * width
    z = type(m)(0.0)
    e = 4 * tap
    keys[e] = wp.where(w00 != z, plane + y0 * width + x0, none)
    keys[e + 1] = wp.where(w01 != z, plane + y0 * width + x0 + 1, none)
    keys[e + 2] = wp.where(w10 != z, plane + (y0 + 1) * width + x0, none)
    keys[e + 3] = wp.where(w11 != z, plane + (y0 + 1) * width + x0 + 1, none)
    weights[e] = w00 * m
    weights[e + 1] = w01 * m
    weights[e + 2] = w10 * m
    weights[e + 3] = w11 * m


@wp.kernel(enable_backward=False)
def sorted_entries_kernel(
    keys: wp.array(dtype=wp.int32),
    order: wp.array(dtype=wp.int64),
    weights: wp.array(dtype=Any),
    first: int,
    t: Taps,
    starts: wp.array(dtype=wp.int32),
    entry_pixels: wp.array(dtype=wp.int32),
    entry_positions: wp.array(dtype=wp.int32),
    entry_weights: wp.array(dtype=Any),
):
    """From the entries sorted by key (``keys`` sorted, ``order`` the stable sort's permutation, E entries; thread i
    is ``wp.tid() + first`` for i in [0, E]): each input pixel's run of entries, ``[starts[r], starts[r + 1])`` for
    pixel key r (``starts`` of ``B G H W + 1`` entries, every one written once), and per sorted entry its tap's
    output pixel p, kernel position k and weight (``t`` the whole batch's, as ``corner_entries_kernel``'s)."""
    i = wp.tid() + first
    E = keys.shape[0]
    rows = starts.shape[0] - 1
    previous = -1
    if i > 0:
        previous = wp.min(keys[i - 1], rows)
    current = rows
    if i < E:
        current = wp.min(keys[i], rows)
        source = int(order[i])
        b, g, k, p = entry_tap(t, source / 4)
        entry_pixels[i] = p
        entry_positions[i] = k
        entry_weights[i] = weights[source]
    for r in range(previous + 1, current + 1):
        starts[r] = i


@wp.kernel(enable_backward=False)
def gathered_input_grad_kernel(
    grad_cols: wp.array3d(dtype=Any),
    starts: wp.array(dtype=wp.int32),
    entry_pixels: wp.array(dtype=wp.int32),
    entry_positions: wp.array(dtype=wp.int32),
    entry_weights: wp.array(dtype=Any),
    t: Taps,
    conv_channels: int,
    first: int,
    grad_xl: wp.array4d(dtype=Any),
):
    """Adds the chunk's share of dL/dx into ``grad_xl`` by gathering: ``t.slices`` threads (lanes) per (image in
    the chunk, input pixel, offset group), lanes fastest (thread i is ``wp.tid() + first``); lane l takes channels
    l, l + slices, ... of the group, summing over the pixel's sorted entries (``sorted_entries_kernel``) whose
    output pixel is in the chunk ``weight * dL/dcols[b - b0, p - p0, column(c, k)]``. A warp's lanes share the
    pixel's entries and read neighbouring channels of the columns' gradient; each thread adds to its own elements
    only."""
    H = grad_xl.shape[1]
    W = grad_xl.shape[2]
    i = wp.tid() + first
    lane = i % t.slices
    rest = i / t.slices
    g = rest % t.offset_groups
    rest = rest / t.offset_groups
    pixel = rest % (H * W)
    bi = rest / (H * W)
    b = t.b0 + bi
    row = (b * t.offset_groups + g) * H * W + pixel
    e0 = starts[row]
    e1 = starts[row + 1]
    y = pixel / W
    xx = pixel - y * W
    for cg in range(lane, t.group_channels, t.slices):
        c = g * t.group_channels + cg
        base = column(t, c, 0, conv_channels)  # the channel's column at kernel position k is base + k Cg
        acc = entry_weights.dtype(0.0)
        for e in range(e0, e1):
            q = entry_pixels[e] - t.p0
            if q >= 0 and q < t.n:
                acc += entry_weights[e] * type(acc)(grad_cols[bi, q, base + entry_positions[e] * conv_channels])
        grad_xl[b, y, xx, c] += grad_xl.dtype(acc)


def _register_overloads() -> None:
    """Instantiate the kernels for float32 and float64, and for float32 arithmetic on float16 / bfloat16
    storage of the input and the columns (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a3 = wp.array3d(dtype=scalar)
        a4 = wp.array4d(dtype=scalar)
        register(channels_last_columns_kernel, scalar, {"xl": a4, "offset": a4, "mask": a4, "cols": a3},
                 half_storage=("xl", "cols"))
        register(corner_entries_kernel, scalar, {"offset": a4, "mask": a4, "weights": a1})
        register(sorted_entries_kernel, scalar, {"weights": a1, "entry_weights": a1})
        register(gathered_input_grad_kernel, scalar, {"grad_cols": a3, "entry_weights": a1, "grad_xl": a4},
                 half_storage="grad_cols")


_register_overloads()
