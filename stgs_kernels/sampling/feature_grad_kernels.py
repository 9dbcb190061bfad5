"""Warp kernels of the sampling's feature gradient *gathered* per pixel instead of scattered per tap.

The scatter (``backward_kernels.py``) adds one float atomic per (sample, level, tap, channel): about 770 M at
nuScenes size, which bounds it by the GPU's atomic throughput. Here the same sums are formed with one integer
atomic per tap instead (channels times fewer), a counting sort of the taps by pixel, in four steps:

1. ``tap_runs_kernel`` (count pass), one thread per (sample, level): counts the taps that land on each pixel
   (``image * S + pixel``; invisible samples and taps outside their level count nowhere);
2. the op turns the counts into each pixel's run of slots (``torch.cumsum``, no sync);
3. ``tap_runs_kernel`` (fill pass), the same threads again: each tap takes the next slot of its pixel's run
   and writes its (sample, level), its pixel and its bilinear weight there;
4. ``feature_grad_gather_kernel``: the sorted taps cut into chunks of a fixed number of slots, a warp-wide
   group of threads per chunk, each thread 4 channels strided by ceil(C / 4) (or, where C and the groups are
   multiples of 4, ``feature_grad_gather_vector_kernel``: 4 neighbouring channels as one 4-vector). The threads
   walk their chunk in order, summing ``weight[sample, level, group] * bilinear weight * dL/dout[row, channel]``
   in registers while the pixel stays the same, and write each pixel's sums once: a plain store where the
   pixel's whole run lies in the chunk, an atomic add where it spans chunks (the gradient is zeroed first, so
   pixels no tap touches read 0). Chunks balance the work: a pixel of the coarsest level may hold a thousand
   taps, one of the finest a few, and a thread per pixel would wait on the longest runs.

The order of a pixel's slots depends on the atomics, so the float sums' order varies from run to run, as
the scatter's does.

Layouts as in ``kernels.py``: sample ``s = (row * P + p) * N + n`` of query row ``row``, image ``b * N + n``.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from .kernels import bilinear_taps, locate


@wp.kernel(enable_backward=False)
def tap_runs_kernel(
    shapes: wp.array2d(dtype=wp.int32),
    start: wp.array(dtype=wp.int32),
    mode: int,
    points: wp.array2d(dtype=Any),
    cams: wp.array2d(dtype=Any),
    locs: wp.array2d(dtype=Any),
    queries_per_batch: int,
    points_per_query: int,
    num_cams: int,
    n_pix: int,
    inv_w: Any,
    inv_h: Any,
    depth_eps: Any,
    fill: int,
    cursor: wp.array(dtype=wp.int32),
    entry_id: wp.array(dtype=wp.int32),
    entry_pixel: wp.array(dtype=wp.int32),
    entry_weight: wp.array(dtype=Any),
):
    """Both passes of the counting sort, over (sample, level) ``tid`` = ``wp.tid()``. ``fill == 0``: ``cursor``
    counts the taps on each pixel (``image * S + pixel``; invisible samples and taps outside their level count
    nowhere; the entries are unused). ``fill == 1``: each tap takes the next slot of its pixel's run
    (``cursor`` starts at the runs' first slots) and writes ``tid``, the pixel and its bilinear weight there."""
    tid = wp.tid()
    n_levels = shapes.shape[0]
    sample = tid / n_levels
    level = tid - sample * n_levels
    r = sample / num_cams
    n = sample - r * num_cams
    image = ((r / points_per_query) / queries_per_batch) * num_cams + n
    xn, yn, vis = locate(mode, points, cams, locs, r, image, sample, inv_w, inv_h, depth_eps)
    if vis:
        idx, bw, _lh, _lw = bilinear_taps(xn, yn, shapes, start, level, n_pix)
        for t in range(4):
            if idx[t] >= 0:  # inside the level
                px = image * n_pix + idx[t]
                slot = wp.atomic_add(cursor, px, 1)
                if fill != 0:
                    entry_id[slot] = tid
                    entry_pixel[slot] = px
                    entry_weight[slot] = bw[t]


@wp.func
def write_pixel(grad_feats: wp.array3d(dtype=Any), runs: wp.array(dtype=wp.int32), place: int, e0: int, e1: int,
                t: int, stride: int, acc: Any):
    """Writes a thread's 4 channel sums (channels ``t + k * stride``, real where below C) of pixel ``place``
    (``image * S + pixel``) summed over the slots ``e0 .. e1 - 1``: stored where the pixel's whole run lies in
    them, added atomically where other chunks hold part of it."""
    n_pix = grad_feats.shape[1]
    n_chan = grad_feats.shape[2]
    image = place / n_pix
    pixel = place - image * n_pix
    whole = runs[place] >= e0 and runs[place + 1] <= e1
    for k in range(4):
        c = t + k * stride
        if c < n_chan:
            if whole:
                grad_feats[image, pixel, c] = acc[k]
            else:
                wp.atomic_add(grad_feats, image, pixel, c, acc[k])


@wp.func
def write_pixel_vector(grad_feats: wp.array3d(dtype=Any), runs: wp.array(dtype=wp.int32), place: int, e0: int,
                       e1: int, t: int, acc: Any):
    """:func:`write_pixel` for a gradient of 4-vectors ``[B * N, S, C / 4]``: the thread's vector t, one 16-byte
    store where the pixel's whole run lies in the slots ``e0 .. e1 - 1``, atomic adds otherwise."""
    n_pix = grad_feats.shape[1]
    image = place / n_pix
    pixel = place - image * n_pix
    if runs[place] >= e0 and runs[place + 1] <= e1:
        grad_feats[image, pixel, t] = acc
    else:
        wp.atomic_add(grad_feats, image, pixel, t, acc)


def _feature_grad_gather_kernel(vector: bool, name: str):
    """The gathering kernel of one channel layout (a compile-time switch): ``feature_grad_gather_kernel`` (4
    channels strided by ceil(C / 4) a thread, any C) and ``feature_grad_gather_vector_kernel`` (``grad_out``
    and ``grad_feats`` arrays of 4-vectors, a thread per 4 neighbouring channels of one group: one 16-byte load
    of a gradient row and one weight per slot; where C and the groups are multiples of 4)."""

    def feature_grad_gather(
        runs: wp.array(dtype=wp.int32),
        entry_id: wp.array(dtype=wp.int32),
        entry_pixel: wp.array(dtype=wp.int32),
        entry_weight: wp.array(dtype=Any),
        weights: wp.array2d(dtype=Any),
        grad_out: wp.array2d(dtype=Any),
        samples_per_row: int,
        n_levels: int,
        num_groups: int,
        chunk: int,
        grad_feats: wp.array3d(dtype=Any),
    ):
        """grad_feats[image, pixel, c] += sum over the slots k of the pixel's run of
        weights[s, level * G + g] * entry_weight[k] * grad_out[row, c], where entry_id[k] = s * L + level,
        entry_pixel[k] = image * S + pixel, row = s / samples_per_row and g is the group of c (``grad_feats``
        zeroed). Thread ``tid`` -> (chunk of slots ``q * chunk ...``, t), ``ceil(C / 4)`` threads per chunk,
        thread t holding channels ``t + k * stride`` (k < 4; vectors: channels ``4 t .. 4 t + 3``): the threads
        of a chunk read the same slots (broadcast) and neighbouring channels of each gradient row (coalesced).
        Chunks past the last slot (``runs[-1]``, known only on the device) return at once."""
        tid = wp.tid()
        if wp.static(vector):
            stride = grad_feats.shape[2]
            n_chan = 4 * stride
        else:
            n_chan = grad_feats.shape[2]
            stride = (n_chan + 3) / 4
        q = tid / stride
        t = tid - q * stride
        total = runs[runs.shape[0] - 1]
        e0 = q * chunk
        if e0 >= total:
            return
        e1 = wp.min(e0 + chunk, total)
        group_size = n_chan / num_groups
        if wp.static(vector):
            zero = type(entry_weight[e0])(0.0)
            group = (4 * t) / group_size
        else:
            last = n_chan - 1
            cs = wp.vec4i(wp.min(t, last), wp.min(t + stride, last), wp.min(t + 2 * stride, last),
                          wp.min(t + 3 * stride, last))
            gs = wp.vec4i(cs[0] / group_size, cs[1] / group_size, cs[2] / group_size, cs[3] / group_size)
            zero = type(grad_out[0, 0])(0.0)
        acc = wp.vector(zero, zero, zero, zero)
        place = entry_pixel[e0]
        for e in range(e0, e1):
            px = entry_pixel[e]
            if px != place:
                if wp.static(vector):
                    write_pixel_vector(grad_feats, runs, place, e0, e1, t, acc)
                else:
                    write_pixel(grad_feats, runs, place, e0, e1, t, stride, acc)
                acc = wp.vector(zero, zero, zero, zero)
                place = px
            sl = entry_id[e]
            s = sl / n_levels
            base = (sl - s * n_levels) * num_groups
            row = s / samples_per_row
            if wp.static(vector):
                acc += (entry_weight[e] * weights[s, base + group]) * grad_out[row, t]
            else:
                w4 = wp.vector(weights[s, base + gs[0]], weights[s, base + gs[1]], weights[s, base + gs[2]],
                               weights[s, base + gs[3]])
                g4 = wp.vector(grad_out[row, cs[0]], grad_out[row, cs[1]], grad_out[row, cs[2]],
                               grad_out[row, cs[3]])
                acc += entry_weight[e] * wp.cw_mul(w4, g4)
        if wp.static(vector):
            write_pixel_vector(grad_feats, runs, place, e0, e1, t, acc)
        else:
            write_pixel(grad_feats, runs, place, e0, e1, t, stride, acc)

    return wp.kernel(feature_grad_gather, enable_backward=False, name=name)


feature_grad_gather_kernel = _feature_grad_gather_kernel(False, "feature_grad_gather_kernel")
feature_grad_gather_vector_kernel = _feature_grad_gather_kernel(True, "feature_grad_gather_vector_kernel")


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        geometry = {"points": a2, "cams": a2, "locs": a2, "inv_w": scalar, "inv_h": scalar, "depth_eps": scalar}
        register(tap_runs_kernel, scalar, {**geometry, "entry_weight": a1})
        register(feature_grad_gather_kernel, scalar, {"entry_weight": a1, "weights": a2, "grad_out": a2,
                                                      "grad_feats": wp.array3d(dtype=scalar)})
        v4 = wp.types.vector(4, scalar)
        register(feature_grad_gather_vector_kernel, scalar, {"entry_weight": a1, "weights": a2,
                                                             "grad_out": wp.array2d(dtype=v4),
                                                             "grad_feats": wp.array3d(dtype=v4)})


_register_overloads()
