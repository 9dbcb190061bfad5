"""Warp kernels of the sampling backward in the forward's vector layout (``SamplePlan.vector_backward``).

Layouts as in ``kernels.py``; ``feats`` and ``grad_out`` are read as arrays of W-vectors (W = 4 neighbouring
channels of float32 / float64 features, 8 of float16 / bfloat16 ones: one load each, of 16 bytes but for float64,
as ``sample_forward_vector_kernel`` reads them). On CUDA a warp (32 consecutive threads) owns one (query row, point),
or one slice of its points (``kernels.point_slice``), and walks its samples (point p, camera n) and levels; lane i
takes the vector runs of one group: with R runs a group, the warp's lanes cover ``32 / R`` groups at once, lane i
run ``i mod R`` of group ``i / R`` (groups of more than 32 runs: every lane loops over its share). For every visible
sample and level a lane

- sums its runs' dot products with dL/dout of the four taps (everything the weight and location gradients need is
  linear in them), and the lanes of a group add theirs by xor shuffles (``segment_sum``): no shared memory and no
  barrier; and
- with ``scatter`` adds ``weight * tap weight * dL/dout`` of its runs into the feature gradient by 4-channel vector
  atomics (``add4_3d``; other rows' samples hit the same pixels), in the same pass as the geometry.

On the CPU a thread owns a (row, slice) alone (``warp_lanes()`` is 1) and loops over every run. The warp owns its
samples and points, so no gradient but the feature one needs an atomic. Location gradients go to ``grad_locs``
(given locations) or through the projection's Jacobian into the point's gradient, summed over the cameras, as in
``backward_kernels.py``; visibility is a step (no gradient at its boundary), invisible samples' weights get 0.
Needs C and the groups' sizes multiples of W, and the runs of a group a power of two or at least 32.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import HALF_STORAGE, SCALARS, register
from .._vector_atomics import add4_3d, segment_sum, warp_lanes
from .backward_kernels import clear_invisible, point_grad
from .kernels import LOCATE_GIVEN, VEC8, bilinear_taps, locate, point_slice, tap_vector, tap_vector8

# one warp, i.e. one point, a CUDA block (an untiled launch): with ~100 registers a thread, blocks of one warp let
# the most warps reside (the SM's register file, not its 32-block limit, bounds them)
LAUNCH_BLOCK_DIM = 32


@wp.func
def lane_runs(lane: int, lanes: int, runs: int):
    """Which vector runs of which groups lane ``lane`` of ``lanes`` takes, for groups of ``runs`` runs (a power of
    two, or at least ``lanes``): ``(seg, slot, run0, passes)``. The ``seg = min(runs, lanes)`` lanes of an aligned
    segment share a group: in the pass over groups ``g0 .. g0 + passes - 1`` (``passes = lanes / seg``) the lane
    takes group ``g0 + slot`` and its runs ``run0, run0 + seg, ...``; the lane of ``run0 == 0`` leads the
    segment."""
    seg = wp.min(runs, lanes)
    slot = lane / seg
    return seg, slot, lane - slot * seg, lanes / seg


def _vector_backward_kernel(half: bool, scatter: bool, name: str):
    """The kernel for 4-vectors of float32 / float64 features or (``half``) 8-vectors of float16 / bfloat16 ones,
    with the feature gradient's vector atomics compiled in or left out (``scatter``: the geometry-only kernel serves
    the gathered feature gradient of ``feature_grad_kernels`` and features without gradient)."""

    def sample_vector_backward(
        feats: wp.array3d(dtype=Any),
        shapes: wp.array2d(dtype=wp.int32),
        start: wp.array(dtype=wp.int32),
        mode: int,
        points: wp.array2d(dtype=Any),
        cams: wp.array2d(dtype=Any),
        locs: wp.array2d(dtype=Any),
        weights: wp.array2d(dtype=Any),
        grad_out: wp.array2d(dtype=Any),
        order: wp.array(dtype=wp.int32),
        queries_per_batch: int,
        points_per_query: int,
        point_slices: int,
        num_cams: int,
        num_groups: int,
        need_geometry: int,
        inv_w: Any,
        inv_h: Any,
        depth_eps: Any,
        first: int,
        grad_feats: wp.array3d(dtype=Any),
        grad_weights: wp.array2d(dtype=Any),
        grad_points: wp.array2d(dtype=Any),
        grad_locs: wp.array2d(dtype=Any),
    ):
        """dL/dfeats (``scatter``: added into ``grad_feats [B * N, S, C]``, zero it first) and, with
        ``need_geometry``, dL/d(weights, points or locations) of ``sample_forward_kernel``; ``feats [B * N, S, C /
        W]`` and ``grad_out [B * Q, C / W]`` are W-vectors. Thread i (``wp.tid() + first``) is lane ``i mod
        warp_lanes()`` of place ``i / warp_lanes()``, a (query row in ``order``, slice of its points). Unneeded
        outputs may be empty arrays; every element of grad_weights / grad_points / grad_locs is written."""
        lanes = warp_lanes()
        tid = wp.tid() + first
        place = tid / lanes
        lane = tid - place * lanes
        row, piece = point_slice(place, point_slices, order)
        b = row / queries_per_batch
        n_pix = feats.shape[1]
        n_levels = shapes.shape[0]
        runs = grad_out.shape[1] / num_groups  # vector runs of a group
        seg, slot, run0, passes = lane_runs(lane, lanes, runs)
        zero = type(inv_w)(0.0)
        one = type(inv_w)(1.0)
        for p in range(piece, points_per_query, point_slices):
            r = row * points_per_query + p
            gp = wp.vector(zero, zero, zero)  # the point's gradient, summed over cameras
            for n in range(num_cams):
                sample = r * num_cams + n
                image = b * num_cams + n
                # vis is the same in every lane of a warp: the shuffles below are reached by all of them
                xn, yn, vis = locate(mode, points, cams, locs, r, image, sample, inv_w, inv_h, depth_eps)
                if not vis:
                    clear_invisible(need_geometry, mode, lane, lanes, n_levels * num_groups, sample, zero, grad_weights,
                                    grad_locs)
                    continue
                gx = zero  # this lane's share of dL/d(xn, yn)
                gy = zero
                for level in range(n_levels):
                    idx, bw, lh, lw = bilinear_taps(xn, yn, shapes, start, level, n_pix)
                    hh = one - lh
                    hw = one - lw
                    sx = type(inv_w)(shapes[level, 1])
                    sy = type(inv_w)(shapes[level, 0])
                    for g0 in range(0, num_groups, passes):
                        g = g0 + slot
                        s = wp.vector(zero, zero, zero, zero)  # taps . dL/dout over the lane's runs (0 outside)
                        wt = zero
                        if g < num_groups:
                            wt = weights[sample, level * num_groups + g]
                            for k in range(run0, runs, seg):
                                t = g * runs + k
                                go = grad_out[row, t]
                                if wp.static(half):
                                    f0 = tap_vector8(feats, image, idx[0], t)
                                    f1 = tap_vector8(feats, image, idx[1], t)
                                    f2 = tap_vector8(feats, image, idx[2], t)
                                    f3 = tap_vector8(feats, image, idx[3], t)
                                else:
                                    f0 = tap_vector(feats, image, idx[0], t, zero)
                                    f1 = tap_vector(feats, image, idx[1], t, zero)
                                    f2 = tap_vector(feats, image, idx[2], t, zero)
                                    f3 = tap_vector(feats, image, idx[3], t, zero)
                                s += wp.vector(wp.dot(go, f0), wp.dot(go, f1), wp.dot(go, f2), wp.dot(go, f3))
                                if wp.static(scatter):
                                    sg = wt * go
                                    for q in range(4):
                                        if idx[q] >= 0:
                                            gq = bw[q] * sg
                                            if wp.static(half):
                                                add4_3d(grad_feats, image, idx[q], 8 * t,
                                                        wp.vec4f(gq[0], gq[1], gq[2], gq[3]))
                                                add4_3d(grad_feats, image, idx[q], 8 * t + 4,
                                                        wp.vec4f(gq[4], gq[5], gq[6], gq[7]))
                                            else:
                                                add4_3d(grad_feats, image, idx[q], 4 * t, gq)
                        # d(lw)/d(xn) = W_l and d(lh)/d(yn) = H_l (align_corners=False)
                        gx += wt * (hh * (s[1] - s[0]) + lh * (s[3] - s[2])) * sx
                        gy += wt * (hw * (s[2] - s[0]) + lw * (s[3] - s[1])) * sy
                        if need_geometry != 0:
                            total = segment_sum(wp.dot(bw, s), seg)
                            if run0 == 0 and g < num_groups:
                                grad_weights[sample, level * num_groups + g] = total
                if need_geometry != 0:
                    gx = segment_sum(gx, lanes)
                    gy = segment_sum(gy, lanes)
                    if mode == LOCATE_GIVEN:
                        if lane == 0:
                            grad_locs[sample, 0] = gx
                            grad_locs[sample, 1] = gy
                    else:
                        g3 = point_grad(cams, image, points, r, gx, gy, inv_w, inv_h)
                        for i in range(3):
                            gp[i] += g3[i]
            if need_geometry != 0 and mode != LOCATE_GIVEN and lane == 0:
                for i in range(3):
                    grad_points[r, i] = gp[i]

    return wp.kernel(sample_vector_backward, enable_backward=False, name=name)


sample_vector_backward_kernel = _vector_backward_kernel(False, True, "sample_vector_backward_kernel")
sample_vector_geometry_backward_kernel = _vector_backward_kernel(False, False, "sample_vector_geometry_backward_kernel")
sample_half_vector_backward_kernel = _vector_backward_kernel(True, True, "sample_half_vector_backward_kernel")
sample_half_vector_geometry_backward_kernel = _vector_backward_kernel(True, False,
                                                                      "sample_half_vector_geometry_backward_kernel")


def _register_overloads() -> None:
    """Instantiate the 4-vector kernels for float32 and float64, the 8-vector ones for float16 / bfloat16 features
    with float32 sums (registered as ``_overloads``' half instances are: under (float32, storage))."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        common = {"points": a2, "cams": a2, "locs": a2, "weights": a2, "inv_w": scalar, "inv_h": scalar,
                  "depth_eps": scalar, "grad_feats": wp.array3d(dtype=scalar), "grad_weights": a2, "grad_points": a2,
                  "grad_locs": a2}
        v4 = wp.types.vector(4, scalar)
        for kernel in (sample_vector_backward_kernel, sample_vector_geometry_backward_kernel):
            register(kernel, scalar, {"feats": wp.array3d(dtype=v4), "grad_out": wp.array2d(dtype=v4), **common})
        if scalar == wp.float32:
            for storage in HALF_STORAGE:
                for kernel in (sample_half_vector_backward_kernel, sample_half_vector_geometry_backward_kernel):
                    register(kernel, (scalar, storage),
                             {"feats": wp.array3d(dtype=wp.types.vector(8, storage)),
                              "grad_out": wp.array2d(dtype=VEC8), **common})


_register_overloads()
