"""Warp kernels of multi-camera multi-scale deformable sampling, with the projection fused in.

A *sample* is one (query row, point p, camera n). Its location is either the projection of a 3D point
through the camera's ``lidar2img`` (``LOCATE_PROJECT``) or a given normalised image location
(``LOCATE_GIVEN``, Sparse4D's interface). A visible sample is read bilinearly on every level
(align_corners=False, zeros outside the level) and added, scaled by its weight of (level, channel group),
into the query row's output.

Layouts (all contiguous, flattened by the op):
  feats   [B * N, S, C]     channels last, S = sum over levels of H_l * W_l, level l starting at start[l]
  shapes  [L, 2] int32      (H_l, W_l);   start [L] int32
  points  [R, 3]            R = B * Q * P rows, point-major within a query (LOCATE_PROJECT)
  cams    [B * N, 16]       lidar2img, row-major (LOCATE_PROJECT)
  locs    [R * N, 2]        normalised (u / W, v / H) (LOCATE_GIVEN)
  weights [R * N, L * G]
  out     [B * Q, C]
  order   [B * Q] int32     the order in which threads take the query rows (empty: as they are)
Channel c belongs to group c / (C / G). The backward kernels are in ``backward_kernels.py``,
``vector_backward_kernels.py`` and ``feature_grad_kernels.py``, the projection alone (``project_points``) in
``projection_kernels.py``.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .. import constants
from .._overloads import HALF_STORAGE, SCALARS, register

LOCATE_PROJECT = wp.constant(constants.LOCATE_PROJECT)
LOCATE_GIVEN = wp.constant(constants.LOCATE_GIVEN)


@wp.func
def project(cams: wp.array2d(dtype=Any), cam: int, x: Any, y: Any, z: Any):
    """Camera-frame ``(u * d, v * d, d)`` of a point (homogeneous row-major 4x4 times (x, y, z, 1))."""
    pu = cams[cam, 0] * x + cams[cam, 1] * y + cams[cam, 2] * z + cams[cam, 3]
    pv = cams[cam, 4] * x + cams[cam, 5] * y + cams[cam, 6] * z + cams[cam, 7]
    d = cams[cam, 8] * x + cams[cam, 9] * y + cams[cam, 10] * z + cams[cam, 11]
    return pu, pv, d


@wp.func
def inside_unit(xn: Any, yn: Any):
    """Sparse4D's and GaussianFormer's rule: a location counts only strictly inside the image."""
    zero = type(xn)(0.0)
    one = type(xn)(1.0)
    return wp.isfinite(xn) and wp.isfinite(yn) and xn > zero and xn < one and yn > zero and yn < one


@wp.func
def locate(
    mode: int,
    points: wp.array2d(dtype=Any),
    cams: wp.array2d(dtype=Any),
    locs: wp.array2d(dtype=Any),
    row: int,
    cam: int,
    sample: int,
    inv_w: Any,
    inv_h: Any,
    depth_eps: Any,
):
    """Normalised location ``(u / W, v / H)`` of a sample and whether it is visible."""
    zero = type(inv_w)(0.0)
    if mode == LOCATE_GIVEN:
        xn = locs[sample, 0]
        yn = locs[sample, 1]
        return xn, yn, inside_unit(xn, yn)
    pu, pv, d = project(cams, cam, points[row, 0], points[row, 1], points[row, 2])
    if not (d > depth_eps):  # also catches NaN
        return zero, zero, False
    xn = pu / d * inv_w
    yn = pv / d * inv_h
    return xn, yn, inside_unit(xn, yn)


@wp.func
def bilinear_taps(xn: Any, yn: Any, shapes: wp.array2d(dtype=wp.int32), start: wp.array(dtype=wp.int32), level: int,
                  n_pix: int):
    """Pixel indices (into S; -1 where outside the level) and weights of the 4 bilinear taps, ordered
    (top-left, top-right, bottom-left, bottom-right), plus the fractional offsets (lh, lw).

    Every index is also bounded by ``n_pix`` (= S), so level tables that disagree with the features (they
    may come from the device unchecked) can never make a kernel read or write out of bounds."""
    half = type(xn)(0.5)
    one = type(xn)(1.0)
    h = shapes[level, 0]
    w = shapes[level, 1]
    s0 = start[level]
    him = yn * type(xn)(h) - half
    wim = xn * type(xn)(w) - half
    fh = wp.floor(him)
    fw = wp.floor(wim)
    h0 = int(fh)
    w0 = int(fw)
    lh = him - fh
    lw = wim - fw
    hh = one - lh
    hw = one - lw
    i00 = -1
    i01 = -1
    i10 = -1
    i11 = -1
    top = h0 >= 0 and h0 < h
    bottom = h0 + 1 >= 0 and h0 + 1 < h
    left = w0 >= 0 and w0 < w
    right = w0 + 1 >= 0 and w0 + 1 < w
    if top and left:
        i00 = s0 + h0 * w + w0
    if top and right:
        i01 = s0 + h0 * w + w0 + 1
    if bottom and left:
        i10 = s0 + (h0 + 1) * w + w0
    if bottom and right:
        i11 = s0 + (h0 + 1) * w + w0 + 1
    zero = type(xn)(0.0)
    w00 = hh * hw
    w01 = hh * lw
    w10 = lh * hw
    w11 = lh * lw
    if i00 >= n_pix or i00 < 0:
        i00 = -1
        w00 = zero
    if i01 >= n_pix or i01 < 0:
        i01 = -1
        w01 = zero
    if i10 >= n_pix or i10 < 0:
        i10 = -1
        w10 = zero
    if i11 >= n_pix or i11 < 0:
        i11 = -1
        w11 = zero
    return wp.vec4i(i00, i01, i10, i11), wp.vector(w00, w01, w10, w11), lh, lw


@wp.func
def inside_taps(idx: wp.vec4i):
    """``idx`` with every tap outside its level (-1; its bilinear weight is 0) replaced by one inside it, or by
    pixel 0 where none is (which only level tables that disagree with the features can cause; every weight is
    then 0). Loops over the taps can then read and add without a branch: the redirected taps contribute an
    exact 0 at a pixel the sample touches anyway (a branch in the channel loops stops the CPU compiler
    vectorising them)."""
    any_inside = wp.max(wp.max(wp.max(idx[0], idx[1]), wp.max(idx[2], idx[3])), 0)
    return wp.vec4i(wp.where(idx[0] >= 0, idx[0], any_inside), wp.where(idx[1] >= 0, idx[1], any_inside),
                    wp.where(idx[2] >= 0, idx[2], any_inside), wp.where(idx[3] >= 0, idx[3], any_inside))


@wp.func
def feat(feats: wp.array3d(dtype=Any), image: int, i: int, c: int, zero: Any):
    """Channel c of pixel i in the compute type of ``zero`` (features may be stored in float16 / bfloat16)."""
    return type(zero)(feats[image, i, c])


@wp.func
def tap4(feats: wp.array3d(dtype=Any), image: int, i: int, c: wp.vec4i, zero: Any):
    """Channels ``c`` of pixel ``i`` in the compute type of ``zero`` (zeros where the tap is outside its level,
    ``i < 0``)."""
    if i < 0:
        return wp.vector(zero, zero, zero, zero)
    return wp.vector(feat(feats, image, i, c[0], zero), feat(feats, image, i, c[1], zero),
                     feat(feats, image, i, c[2], zero), feat(feats, image, i, c[3], zero))


@wp.func
def tap_channel(feats: wp.array3d(dtype=Any), image: int, j: wp.vec4i, c: int, zero: Any):
    """Channel c of the four (clamped, see :func:`inside_taps`) taps ``j``, in the compute type of ``zero``."""
    return wp.vector(feat(feats, image, j[0], c, zero), feat(feats, image, j[1], c, zero),
                     feat(feats, image, j[2], c, zero), feat(feats, image, j[3], c, zero))


@wp.func
def ordered_row(i: int, order: wp.array(dtype=wp.int32)):
    """The query row handled in place ``i``: ``order[i]`` (rows of nearby queries handled by neighbouring
    threads read neighbouring pixels, which the caches serve), or ``i`` itself where ``order`` is empty."""
    if order.shape[0] > 0:
        return int(order[i])
    return i


@wp.func
def point_slice(place: int, point_slices: int, order: wp.array(dtype=wp.int32)):
    """(query row (through ``order``), slice) of a place when each row's points are cut into ``point_slices``
    slices, slice s holding the points ``s, s + point_slices, ...``: ``point_slices`` neighbouring places per row."""
    slot = place / point_slices
    return ordered_row(slot, order), place - slot * point_slices


@wp.func
def strided_channels(tid: int, n_chan: int, point_slices: int, queries_per_batch: int,
                     order: wp.array(dtype=wp.int32)):
    """The GPU's layout, thread -> (query row (through ``order``), point slice (:func:`point_slice`), batch, c0,
    stride, cs): ``stride = ceil(C / 4)`` threads per (row, slice); the thread's channels are ``c0 + k * stride``
    for k < 4, real where below C; ``cs`` holds them clamped into range (the clamped copies are read, never
    written)."""
    stride = (n_chan + 3) / 4
    place = tid / stride
    t = tid - place * stride
    last = n_chan - 1
    cs = wp.vec4i(wp.min(t, last), wp.min(t + stride, last), wp.min(t + 2 * stride, last),
                  wp.min(t + 3 * stride, last))
    row, piece = point_slice(place, point_slices, order)
    return row, piece, row / queries_per_batch, t, stride, cs


@wp.func
def vector_channels(tid: int, n_vec: int, point_slices: int, queries_per_batch: int,
                    order: wp.array(dtype=wp.int32)):
    """The GPU's layout for features read as 4-vectors, thread -> (query row (through ``order``), point slice
    (:func:`point_slice`), batch, t): ``n_vec = C / 4`` threads per (row, slice), thread t owning the channels
    ``4 t .. 4 t + 3`` (one group's: the op uses it where groups hold multiples of 4 channels)."""
    place = tid / n_vec
    row, piece = point_slice(place, point_slices, order)
    return row, piece, row / queries_per_batch, tid - place * n_vec


@wp.func
def tap_vector(feats: wp.array3d(dtype=Any), image: int, i: int, t: int, zero: Any):
    """The 4-vector t of pixel i (one 16-byte load of float32 features), zeros where the tap is outside its level
    (``i < 0``)."""
    if i < 0:
        return wp.vector(zero, zero, zero, zero)
    return feats[image, i, t]


# 8 neighbouring float32 sums of the half layout (its features are 8-vectors of float16 / bfloat16: 16 bytes)
VEC8 = wp.types.vector(8, wp.float32)


@wp.func
def tap_vector8(feats: wp.array3d(dtype=Any), image: int, i: int, t: int):
    """The 8-vector t of pixel i of half features (one 16-byte load) in float32, zeros where the tap is outside
    its level (``i < 0``)."""
    if i < 0:
        return VEC8()
    return VEC8(feats[image, i, t])


@wp.func
def block_channels(tid: int, n_chan: int, channels_per_thread: int, queries_per_batch: int,
                   order: wp.array(dtype=wp.int32)):
    """The serial CPU's layout, thread -> (query row (through ``order``), batch, c0, c1): the contiguous block
    ``c0 .. c1 - 1`` of ``channels_per_thread`` channels."""
    blocks = (n_chan + channels_per_thread - 1) / channels_per_thread
    i = tid / blocks
    c0 = (tid - i * blocks) * channels_per_thread
    row = ordered_row(i, order)
    return row, row / queries_per_batch, c0, wp.min(c0 + channels_per_thread, n_chan)


@wp.func
def group_weights(weights: wp.array2d(dtype=Any), sample: int, level: int, num_groups: int, group_size: int,
                  c: wp.vec4i):
    """The sample's weights of (level, group of channel c[k]) for the 4 channels of a strided thread."""
    base = level * num_groups
    return wp.vector(weights[sample, base + c[0] / group_size], weights[sample, base + c[1] / group_size],
                     weights[sample, base + c[2] / group_size], weights[sample, base + c[3] / group_size])


STRIDED, VECTOR, HALF_VECTOR, BLOCK = "strided", "vector", "half_vector", "block"


def _sample_forward_kernel(layout: str, name: str):
    """The forward kernel of one channel layout, a compile-time switch: ``sample_forward_kernel`` (strided,
    the GPU's for any C), ``sample_forward_vector_kernel`` (4-vectors, the GPU's where C and the groups are
    multiples of 4), ``sample_forward_half_vector_kernel`` (8-vectors of half features, the GPU's for them where
    C and the groups are multiples of 8) and ``sample_forward_block_kernel`` (blocks, the serial CPU's) each hold
    only their own layout's registers."""
    strided_layout = layout == STRIDED
    half_layout = layout == HALF_VECTOR
    vector_layout = layout == VECTOR or half_layout
    lanes = 8 if half_layout else 4  # channels a thread of the vector layouts owns

    def sample_forward(
        feats: wp.array3d(dtype=Any),
        shapes: wp.array2d(dtype=wp.int32),
        start: wp.array(dtype=wp.int32),
        mode: int,
        points: wp.array2d(dtype=Any),
        cams: wp.array2d(dtype=Any),
        locs: wp.array2d(dtype=Any),
        weights: wp.array2d(dtype=Any),
        order: wp.array(dtype=wp.int32),
        queries_per_batch: int,
        points_per_query: int,
        point_slices: int,
        num_cams: int,
        num_groups: int,
        channels_per_thread: int,
        inv_w: Any,
        inv_h: Any,
        depth_eps: Any,
        first: int,
        out: wp.array2d(dtype=Any),
    ):
        """out[row, c] = sum over (p, n visible, l) of weight[p, n, l, g(c)] * bilinear(feats[b, n, l], loc)[c].

        Strided (:func:`strided_channels`, the GPU): one thread per (query row, slice of its points, 4 channels
        strided by ceil(C / 4)), summed in registers: the projection and the taps of a sample are computed once per
        4 channels, and neighbouring threads read neighbouring channels of a tap (``channels_per_thread`` unused).
        Vectors (:func:`vector_channels`, the GPU where C and C / G are multiples of 4): ``feats`` and ``out`` are
        arrays of 4-vectors ``[B * N, S, C / 4]`` / ``[B * Q, C / 4]``, one thread per (query row, slice, 4
        neighbouring channels of one group): a tap is one 16-byte load and a level one weight, a quarter of
        the strided layout's load instructions (the sums in registers as there). The half layout is the same
        with 8-vectors: 8 channels of float16 / bfloat16 features a 16-byte load, summed into float32 ones.
        With one slice a thread stores its sums; with more (a row's points spread over ``point_slices`` threads,
        so that many more, shorter walks share the GPU) it adds them to ``out`` atomically (zero it first).
        Blocks (:func:`block_channels`, the serial CPU; ``point_slices`` must be 1): one thread per (query row,
        block of ``channels_per_thread`` channels), so the projection and the taps are computed once per sample;
        each thread owns its outputs, and the CPU runs ranges of threads at once (thread i is ``wp.tid() +
        first``). Rows are taken in ``order`` (:func:`ordered_row`)."""
        n_chan = out.shape[1]
        if wp.static(vector_layout):
            n_chan = wp.static(lanes) * out.shape[1]
        n_pix = feats.shape[1]
        n_levels = shapes.shape[0]
        group_size = n_chan / num_groups
        zero = type(inv_w)(0.0)
        tid = wp.tid() + first
        piece = int(0)
        if wp.static(half_layout):
            row, piece, b, t = vector_channels(tid, out.shape[1], point_slices, queries_per_batch, order)
            group = (8 * t) / group_size
            acc8 = VEC8()
        elif wp.static(vector_layout):
            row, piece, b, t = vector_channels(tid, out.shape[1], point_slices, queries_per_batch, order)
            group = (4 * t) / group_size
            acc4 = wp.vector(zero, zero, zero, zero)
        elif wp.static(strided_layout):
            row, piece, b, c0, stride, cs = strided_channels(tid, n_chan, point_slices, queries_per_batch,
                                                             order)
            acc4 = wp.vector(zero, zero, zero, zero)
        else:
            row, b, c0, c1 = block_channels(tid, n_chan, channels_per_thread, queries_per_batch, order)
            for c in range(c0, c1):
                out[row, c] = zero
        for p in range(piece, points_per_query, point_slices):
            r = row * points_per_query + p
            for n in range(num_cams):
                sample = r * num_cams + n
                image = b * num_cams + n
                xn, yn, vis = locate(mode, points, cams, locs, r, image, sample, inv_w, inv_h, depth_eps)
                if vis:
                    for level in range(n_levels):
                        idx, bw, lh, lw = bilinear_taps(xn, yn, shapes, start, level, n_pix)
                        if wp.static(half_layout):
                            v8 = bw[0] * tap_vector8(feats, image, idx[0], t)
                            v8 += bw[1] * tap_vector8(feats, image, idx[1], t)
                            v8 += bw[2] * tap_vector8(feats, image, idx[2], t)
                            v8 += bw[3] * tap_vector8(feats, image, idx[3], t)
                            acc8 += weights[sample, level * num_groups + group] * v8
                        elif wp.static(vector_layout):
                            v4 = bw[0] * tap_vector(feats, image, idx[0], t, zero)
                            v4 += bw[1] * tap_vector(feats, image, idx[1], t, zero)
                            v4 += bw[2] * tap_vector(feats, image, idx[2], t, zero)
                            v4 += bw[3] * tap_vector(feats, image, idx[3], t, zero)
                            acc4 += weights[sample, level * num_groups + group] * v4
                        elif wp.static(strided_layout):
                            v4 = bw[0] * tap4(feats, image, idx[0], cs, zero)
                            v4 += bw[1] * tap4(feats, image, idx[1], cs, zero)
                            v4 += bw[2] * tap4(feats, image, idx[2], cs, zero)
                            v4 += bw[3] * tap4(feats, image, idx[3], cs, zero)
                            acc4 += wp.cw_mul(group_weights(weights, sample, level, num_groups, group_size, cs), v4)
                        else:
                            # taps outside the level (weight 0) read a tap inside it (branch-free, see inside_taps)
                            j = inside_taps(idx)
                            for g in range(c0 / group_size, (c1 - 1) / group_size + 1):
                                wt = weights[sample, level * num_groups + g]
                                for c in range(wp.max(c0, g * group_size), wp.min(c1, (g + 1) * group_size)):
                                    v = wp.dot(bw, tap_channel(feats, image, j, c, zero))
                                    # a plain read-modify-write: Warp's ``+=`` on an array is atomic
                                    out[row, c] = out[row, c] + wt * v
        if wp.static(half_layout):
            if point_slices == 1:
                out[row, t] = acc8
            else:
                wp.atomic_add(out, row, t, acc8)
        elif wp.static(vector_layout):
            if point_slices == 1:
                out[row, t] = acc4
            else:
                wp.atomic_add(out, row, t, acc4)
        elif wp.static(strided_layout):
            for k in range(4):
                if c0 + k * stride < n_chan:
                    if point_slices == 1:
                        out[row, c0 + k * stride] = acc4[k]
                    else:
                        wp.atomic_add(out, row, c0 + k * stride, acc4[k])

    return wp.kernel(sample_forward, enable_backward=False, name=name)


sample_forward_kernel = _sample_forward_kernel(STRIDED, "sample_forward_kernel")
sample_forward_vector_kernel = _sample_forward_kernel(VECTOR, "sample_forward_vector_kernel")
sample_forward_half_vector_kernel = _sample_forward_kernel(HALF_VECTOR, "sample_forward_half_vector_kernel")
sample_forward_block_kernel = _sample_forward_kernel(BLOCK, "sample_forward_block_kernel")


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        a3 = wp.array3d(dtype=scalar)
        common = {"points": a2, "cams": a2, "locs": a2, "weights": a2, "inv_w": scalar, "inv_h": scalar,
                  "depth_eps": scalar}
        # features may be stored in half precision (summed in float32)
        for kernel in (sample_forward_kernel, sample_forward_block_kernel):
            register(kernel, scalar, {"feats": a3, "out": a2, **common}, half_storage="feats")
        # float32 / float64 features; half ones as 8-vectors (16 bytes, one load like 4 float32) summed in float32
        v4 = wp.types.vector(4, scalar)
        register(sample_forward_vector_kernel, scalar,
                 {"feats": wp.array3d(dtype=v4), "out": wp.array2d(dtype=v4), **common})
        if scalar == wp.float32:
            for storage in HALF_STORAGE:  # registered as _overloads' half instances are: (float32, storage)
                register(sample_forward_half_vector_kernel, (scalar, storage),
                         {"feats": wp.array3d(dtype=wp.types.vector(8, storage)), "out": wp.array2d(dtype=VEC8),
                          **common})


_register_overloads()
