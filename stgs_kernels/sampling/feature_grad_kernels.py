"""Warp kernels of the sampling's feature gradient *gathered* per pixel instead of scattered per tap.

The scatter (``backward_kernels.py``) adds one float atomic per (sample, level, tap, channel): about 770 M at
nuScenes size, which bounds it by the GPU's atomic throughput. Here the same sums are formed with one integer
atomic per tap instead (channels times fewer), a counting sort of the taps by pixel, in four steps:

1. ``tap_runs_kernel`` (count pass), one thread per (sample, level): counts the taps that land on each pixel
   (``image * S + pixel``; invisible samples and taps outside their level count nowhere);
2. the op turns the counts into each pixel's run of slots (``torch.cumsum``, no sync);
3. ``tap_runs_kernel`` (fill pass), the same threads again: each tap takes the next slot of its pixel's run
   and writes its (sample, level) and bilinear weight there;
4. ``feature_grad_gather_kernel``, a thread per (pixel, channel): the pixel's gradient is the sum over its
   run of ``weight[sample, level, group] * bilinear weight * dL/dout[row, channel]``, written once with a
   plain store (every element of the output is written; nothing needs zeroing).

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
    entry_weight: wp.array(dtype=Any),
):
    """Both passes of the counting sort, over (sample, level) ``tid`` = ``wp.tid()``. ``fill == 0``: ``cursor``
    counts the taps on each pixel (``image * S + pixel``; invisible samples and taps outside their level count
    nowhere; the entries are unused). ``fill == 1``: each tap takes the next slot of its pixel's run
    (``cursor`` starts at the runs' first slots) and writes ``tid`` and its bilinear weight there."""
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
                slot = wp.atomic_add(cursor, image * n_pix + idx[t], 1)
                if fill != 0:
                    entry_id[slot] = tid
                    entry_weight[slot] = bw[t]


@wp.kernel(enable_backward=False)
def feature_grad_gather_kernel(
    runs: wp.array(dtype=wp.int32),
    entry_id: wp.array(dtype=wp.int32),
    entry_weight: wp.array(dtype=Any),
    weights: wp.array2d(dtype=Any),
    grad_out: wp.array2d(dtype=Any),
    samples_per_row: int,
    n_levels: int,
    num_groups: int,
    grad_feats: wp.array3d(dtype=Any),
):
    """grad_feats[image, pixel, c] = sum over the slots k of the pixel's run (``runs[i] ... runs[i + 1] - 1``,
    i = image * S + pixel) of weights[s, level * G + g] * entry_weight[k] * grad_out[row, c], where
    entry_id[k] = s * L + level, row = s / samples_per_row and g is the group of c. One thread per (pixel,
    channel): the threads of a pixel read the same entries (broadcast) and neighbouring channels of each
    gradient row (coalesced)."""
    tid = wp.tid()
    n_chan = grad_feats.shape[2]
    place = tid / n_chan
    c = tid - place * n_chan
    n_pix = grad_feats.shape[1]
    image = place / n_pix
    pixel = place - image * n_pix
    g = c / (n_chan / num_groups)
    acc = type(grad_out[0, 0])(0.0)
    for k in range(runs[place], runs[place + 1]):
        sl = entry_id[k]
        s = sl / n_levels
        level = sl - s * n_levels
        acc += weights[s, level * num_groups + g] * entry_weight[k] * grad_out[s / samples_per_row, c]
    grad_feats[image, pixel, c] = acc


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        geometry = {"points": a2, "cams": a2, "locs": a2, "inv_w": scalar, "inv_h": scalar, "depth_eps": scalar}
        register(tap_runs_kernel, scalar, {**geometry, "entry_weight": a1})
        register(feature_grad_gather_kernel, scalar, {"entry_weight": a1, "weights": a2, "grad_out": a2,
                                                      "grad_feats": wp.array3d(dtype=scalar)})


_register_overloads()
