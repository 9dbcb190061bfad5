"""Warp kernels of the modulated deformable 2D convolution (DCNv2): the bilinear columns of a chunk of output
pixels, and the gradients that flow back through them to the input, the offsets and the mask.

A *tap* is one (image b, offset group g, kernel position k = i * kw + j, output pixel p = oh * Wo + ow). It reads
the input at ``y = oh * sh - ph + i * dh + offset[b, 2 (g K + k), oh, ow]`` and
``x = ow * sw - pw + j * dw + offset[b, 2 (g K + k) + 1, oh, ow]`` bilinearly, in pixel coordinates (torchvision's
and mmcv's convention: pixel centres at integers, zero outside; a location with y <= -1, y >= H, x <= -1 or
x >= W reads 0), scaled by ``mask[b, g K + k, oh, ow]``, for every channel of its offset group.

Layouts (channels first, as torchvision's op):
  x       [B, C, H, W]          offset [B, 2 G K, Ho, Wo]   mask [B, G K, Ho, Wo] (empty: no mask)
  cols    [nb, C K, n]          the columns of images b0 .. b0 + nb - 1 and output pixels p0 .. p0 + n - 1:
                                row c K + k, column p - p0 (the rows of ``weight.view(Cout, -1)``'s columns)
Generic in the float type (float32 in production, float64 for gradient checks); ``x``, ``cols`` and the
columns' gradient may also be stored in float16 / bfloat16 with float32 arithmetic.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register


@wp.struct
class Taps:
    """The convolution's geometry, shared by the kernels."""

    kh: int
    kw: int
    stride_h: int
    stride_w: int
    pad_h: int
    pad_w: int
    dil_h: int
    dil_w: int
    offset_groups: int
    group_channels: int  # C / offset_groups
    slices: int  # threads per tap, each taking slice_channels of its group's channels
    slice_channels: int
    out_w: int
    b0: int  # first image of the chunk
    p0: int  # first output pixel of the chunk
    n: int  # output pixels in the chunk


@wp.func
def tap_location(t: Taps, offset: wp.array4d(dtype=Any), b: int, g: int, k: int, oh: int, ow: int):
    """(y, x) in input pixels of a tap."""
    K = t.kh * t.kw
    i = k / t.kw
    j = k - i * t.kw
    c = 2 * (g * K + k)
    y = type(offset[b, c, oh, ow])(oh * t.stride_h - t.pad_h + i * t.dil_h) + offset[b, c, oh, ow]
    x = type(offset[b, c, oh, ow])(ow * t.stride_w - t.pad_w + j * t.dil_w) + offset[b, c + 1, oh, ow]
    return y, x


@wp.func
def corner_weights(y: Any, x: Any, height: int, width: int):
    """Bilinear corner weights (w00, w01, w10, w11) of (y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1) with
    y0 = floor(y), x0 = floor(x); zero for corners outside the image and for every corner of a location outside
    (-1, H) x (-1, W). Returns the weights, y0, x0 and the fractions (ly, lx)."""
    zero = type(y)(0.0)
    one = type(y)(1.0)
    fy = wp.floor(y)
    fx = wp.floor(x)
    y0 = int(fy)
    x0 = int(fx)
    ly = y - fy
    lx = x - fx
    inside = y > -one and x > -one and y < type(y)(height) and x < type(y)(width)
    if not inside:
        # a location outside, or not finite: reads zero, and its fractions are zero too
        y0 = -2
        x0 = -2
        ly = zero
        lx = zero
    top = inside and y0 >= 0
    bottom = inside and y0 + 1 < height
    left = inside and x0 >= 0
    right = inside and x0 + 1 < width
    w00 = zero
    w01 = zero
    w10 = zero
    w11 = zero
    if top and left:
        w00 = (one - ly) * (one - lx)
    if top and right:
        w01 = (one - ly) * lx
    if bottom and left:
        w10 = ly * (one - lx)
    if bottom and right:
        w11 = ly * lx
    return w00, w01, w10, w11, y0, x0, ly, lx


@wp.func
def corner_indices(y0: int, x0: int, height: int, width: int):
    """The rows (y0, y0 + 1) and columns (x0, x0 + 1) of the corners, clamped into the image (a corner outside is
    read there with weight 0)."""
    return (wp.min(wp.max(y0, 0), height - 1), wp.min(wp.max(y0 + 1, 0), height - 1),
            wp.min(wp.max(x0, 0), width - 1), wp.min(wp.max(x0 + 1, 0), width - 1))


@wp.func
def thread_tap(t: Taps, tid: int):
    """Thread ``tid``'s tap and channel slice: (image in the chunk, offset group, kernel position, pixel in the
    chunk, first channel, end channel) of its group; pixels fastest, then kernel positions, slices, groups."""
    K = t.kh * t.kw
    q = tid % t.n
    rest = tid / t.n
    k = rest % K
    rest = rest / K
    sl = rest % t.slices
    rest = rest / t.slices
    c0 = sl * t.slice_channels
    return rest / t.offset_groups, rest % t.offset_groups, k, q, c0, wp.min(c0 + t.slice_channels, t.group_channels)


@wp.func
def output_pixel(t: Taps, q: int):
    """(row, column) of the chunk's output pixel ``q``."""
    p = t.p0 + q
    oh = p / t.out_w
    return oh, p - oh * t.out_w


@wp.func
def tap_mask(mask: wp.array4d(dtype=Any), b: int, channel: int, oh: int, ow: int, like: Any):
    """The tap's modulation: ``mask[b, channel, oh, ow]``, or 1 without a mask."""
    m = type(like)(1.0)
    if mask.shape[0] > 0:
        m = mask[b, channel, oh, ow]
    return m


@wp.func
def tap_bilinear(t: Taps, offset: wp.array4d(dtype=Any), mask: wp.array4d(dtype=Any), b: int, g: int, k: int, q: int,
                 height: int, width: int):
    """What a tap's bilinear read needs: its output pixel (oh, ow), the corner weights w00 .. w11 (without the mask),
    its modulation m, the corners' clamped rows and columns (ya, yb, xa, xb), (y0, x0) and the fractions (ly,
    lx) (:func:`corner_weights`, :func:`corner_indices`)."""
    oh, ow = output_pixel(t, q)
    y, xx = tap_location(t, offset, b, g, k, oh, ow)
    w00, w01, w10, w11, y0, x0, ly, lx = corner_weights(y, xx, height, width)
    m = tap_mask(mask, b, g * (t.kh * t.kw) + k, oh, ow, y)
    ya, yb, xa, xb = corner_indices(y0, x0, height, width)
    return oh, ow, w00, w01, w10, w11, m, ya, yb, xa, xb, y0, x0, ly, lx


@wp.func
def corner_support(y0: int, x0: int, height: int, width: int, one: Any):
    """(top, bottom, left, right): 1 where that side's corners count in the coordinate gradient (inside the image:
    the support of their weights), else 0."""
    z = one - one
    return (wp.where(y0 >= 0, one, z), wp.where(y0 + 1 < height and y0 >= -1, one, z), wp.where(x0 >= 0, one, z),
            wp.where(x0 + 1 < width and x0 >= -1, one, z))


@wp.func
def geometry_terms(gc: Any, v00: Any, v01: Any, v10: Any, v11: Any, w00: Any, w01: Any, w10: Any, w11: Any, ly: Any,
                   lx: Any):
    """One channel's share of a tap's (dL/dmask, dL/dy / m, dL/dx / m): ``gc`` its dL/dcol, ``v..`` the corners'
    values times their support (:func:`corner_support`), ``w..`` the corner weights, (ly, lx) the fractions."""
    one = type(ly)(1.0)
    return (gc * (w00 * v00 + w01 * v01 + w10 * v10 + w11 * v11), gc * ((one - lx) * (v10 - v00) + lx * (v11 - v01)),
            gc * ((one - ly) * (v01 - v00) + ly * (v11 - v10)))


@wp.kernel(enable_backward=False)
def columns_kernel(
    x: wp.array4d(dtype=Any),
    offset: wp.array4d(dtype=Any),
    mask: wp.array4d(dtype=Any),
    t: Taps,
    first: int,
    cols: wp.array3d(dtype=Any),
):
    """cols[b - b0, c K + k, p - p0] = mask * bilinear(x[b, c], tap location) for the channels c of one slice of
    the tap's offset group; ``t.slices`` threads per tap of the chunk (pixel fastest), thread i is
    ``wp.tid() + first``."""
    K = t.kh * t.kw
    bi, g, k, q, c0, c1 = thread_tap(t, wp.tid() + first)
    b = t.b0 + bi
    oh, ow, w00, w01, w10, w11, m, ya, yb, xa, xb, y0, x0, ly, lx = tap_bilinear(t, offset, mask, b, g, k, q,
                                                                                 x.shape[2], x.shape[3])
    w00 *= m
    w01 *= m
    w10 *= m
    w11 *= m
    for cg in range(c0, c1):
        c = g * t.group_channels + cg
        v = (w00 * type(m)(x[b, c, ya, xa]) + w01 * type(m)(x[b, c, ya, xb]) + w10 * type(m)(x[b, c, yb, xa])
             + w11 * type(m)(x[b, c, yb, xb]))
        cols[bi, c * K + k, q] = cols.dtype(v)


@wp.kernel(enable_backward=False)
def columns_backward_kernel(
    x: wp.array4d(dtype=Any),
    offset: wp.array4d(dtype=Any),
    mask: wp.array4d(dtype=Any),
    grad_cols: wp.array3d(dtype=Any),
    t: Taps,
    need_input: int,
    need_geometry: int,
    first: int,
    grad_x: wp.array4d(dtype=Any),
    grad_offset: wp.array4d(dtype=Any),
    grad_mask: wp.array4d(dtype=Any),
):
    """From dL/dcols of the chunk: adds dL/dx into ``grad_x`` (atomically, with ``need_input``) and writes the
    taps' dL/doffset and dL/dmask (with ``need_geometry``; dL/dmask only where there is a mask), stored by a tap's
    one thread or, with several slices, added by each into zeroed gradients. Threads as ``columns_kernel``'s;
    thread i is ``wp.tid() + first``."""
    K = t.kh * t.kw
    bi, g, k, q, c0, c1 = thread_tap(t, wp.tid() + first)
    b = t.b0 + bi
    H = x.shape[2]
    W = x.shape[3]
    oh, ow, w00, w01, w10, w11, m, ya, yb, xa, xb, y0, x0, ly, lx = tap_bilinear(t, offset, mask, b, g, k, q, H, W)
    top, bottom, left, right = corner_support(y0, x0, H, W, type(m)(1.0))
    gy = type(m)(0.0)
    gx = type(m)(0.0)
    gm = type(m)(0.0)
    z = type(m)(0.0)
    for cg in range(c0, c1):
        c = g * t.group_channels + cg
        gc = type(m)(grad_cols[bi, c * K + k, q])
        if need_input != 0:
            gcm = gc * m
            if w00 != z:
                wp.atomic_add(grad_x, b, c, ya, xa, grad_x.dtype(gcm * w00))
            if w01 != z:
                wp.atomic_add(grad_x, b, c, ya, xb, grad_x.dtype(gcm * w01))
            if w10 != z:
                wp.atomic_add(grad_x, b, c, yb, xa, grad_x.dtype(gcm * w10))
            if w11 != z:
                wp.atomic_add(grad_x, b, c, yb, xb, grad_x.dtype(gcm * w11))
        if need_geometry != 0:
            dm, dy, dx = geometry_terms(
                gc, type(m)(x[b, c, ya, xa]) * top * left, type(m)(x[b, c, ya, xb]) * top * right,
                type(m)(x[b, c, yb, xa]) * bottom * left, type(m)(x[b, c, yb, xb]) * bottom * right,
                w00, w01, w10, w11, ly, lx)
            gm += dm
            gy += dy
            gx += dx
    if need_geometry != 0:
        c = 2 * (g * K + k)
        if t.slices == 1:
            grad_offset[b, c, oh, ow] = gy * m
            grad_offset[b, c + 1, oh, ow] = gx * m
            if mask.shape[0] > 0:
                grad_mask[b, g * K + k, oh, ow] = gm
        else:
            # each slice adds its channels' share into the zeroed gradients
            wp.atomic_add(grad_offset, b, c, oh, ow, gy * m)
            wp.atomic_add(grad_offset, b, c + 1, oh, ow, gx * m)
            if mask.shape[0] > 0:
                wp.atomic_add(grad_mask, b, g * K + k, oh, ow, gm)


def _register_overloads() -> None:
    """Instantiate the kernels for float32 and float64, and for float32 arithmetic on float16 / bfloat16
    storage of the input and the columns (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a3 = wp.array3d(dtype=scalar)
        a4 = wp.array4d(dtype=scalar)
        register(columns_kernel, scalar, {"x": a4, "offset": a4, "mask": a4, "cols": a3},
                 half_storage=("x", "cols"))
        register(columns_backward_kernel, scalar,
                 {"x": a4, "offset": a4, "mask": a4, "grad_cols": a3, "grad_x": a4, "grad_offset": a4,
                  "grad_mask": a4}, half_storage=("x", "grad_cols"))


_register_overloads()
