"""The Warp kernel of the sampling backward: every gradient in one walk over the samples, a block per query row
(or per point of it).

Layouts as in ``kernels.py``. One block of ``lanes`` threads (``wp.block_dim()``; 32 on the GPU, 1 on the
CPU) owns one query row ``row`` = (batch, query), or one slice of its points (``kernels.point_slice``; on the
GPU a block per point), and walks those samples (point p, camera n) and levels, as the forward does. Lane ``i``
handles the contiguous chunk ``i * chunk ... (i + 1) * chunk - 1`` of each group's
channels (``chunk = ceil(group_size / lanes)``): on the GPU, with 32 channels a group, one channel a lane and
one coalesced line per group; on the CPU a whole group in a loop the compiler can vectorise. For every
visible sample and level a lane

- scatters ``weight * tap weight * dL/dout`` of its channels into the feature gradient (atomics: other rows'
  samples hit the same pixels), and
- sums its channels' share of the dot products the weight and location gradients need (everything there
  is linear in the four taps' dot products with dL/dout over a group),

and the block adds the lanes' shares with a tile reduction (a warp shuffle on the GPU; the CPU's kernels,
untiled, have a single lane and no reduction); lane 0 writes the sums. The block owns its samples and points,
so no gradient but the feature one needs an atomic.

A sample's location gradient goes to ``grad_locs`` (given locations) or, through the projection's Jacobian,
into its point's gradient, summed over the cameras. Visibility is a step: its boundary gets no gradient;
invisible samples' weights get 0.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from .kernels import LOCATE_GIVEN, bilinear_taps, inside_taps, locate, point_slice, project, tap_channel

# groups whose weight gradients one tile reduction sums at once
# threads of a block, one block per query row: a warp on the GPU, whose lanes read neighbouring channels;
# on the CPU the launch resolves to one thread for all channels
LAUNCH_BLOCK_DIM = 32
GROUPS_PER_REDUCTION = 4


@wp.func
def clear_invisible(need_geometry: int, mode: int, lane: int, lanes: int, n_weights: int, sample: int, zero: Any,
                    grad_weights: wp.array2d(dtype=Any), grad_locs: wp.array2d(dtype=Any)):
    """An invisible sample's gradients (with ``need_geometry``): its ``n_weights`` weights' (lane ``lane`` of
    ``lanes`` writing every ``lanes``-th) and, for given locations, its location's (lane 0), all 0."""
    if need_geometry != 0:
        for i in range(lane, n_weights, lanes):
            grad_weights[sample, i] = zero
        if mode == LOCATE_GIVEN and lane == 0:
            grad_locs[sample, 0] = zero
            grad_locs[sample, 1] = zero


@wp.func
def point_grad(cams: wp.array2d(dtype=Any), image: int, points: wp.array2d(dtype=Any), r: int, gx: Any, gy: Any,
               inv_w: Any, inv_h: Any):
    """dL/d(point ``r``) of a sample's dL/d(xn, yn) through camera ``image``'s projection: xn = (pu / d) / W, so
    d xn / d X_i = (M[0, i] - u M[2, i]) / (d W), likewise for yn."""
    pu, pv, d = project(cams, image, points[r, 0], points[r, 1], points[r, 2])
    u = pu / d
    v = pv / d
    su = gx * inv_w / d
    sv = gy * inv_h / d
    return wp.vector(su * (cams[image, 0] - u * cams[image, 8]) + sv * (cams[image, 4] - v * cams[image, 8]),
                     su * (cams[image, 1] - u * cams[image, 9]) + sv * (cams[image, 5] - v * cams[image, 9]),
                     su * (cams[image, 2] - u * cams[image, 10]) + sv * (cams[image, 6] - v * cams[image, 10]))


def _backward_kernel(scatter_features: bool, lane_channel: bool, name: str, serial: bool = False):
    """The backward kernel with the feature-gradient scatter compiled in or left out (``scatter_features``, a
    compile-time switch: the geometry-only kernel holds fewer registers, and serves frames whose features
    need no gradient and the gathered feature gradient of ``feature_grad_kernels``). ``lane_channel`` (geometry
    only, for groups of at most ``lanes`` channels) gives each lane the single channel ``g * group_size + lane``
    of each group in place of the loop over its chunk: with no loop inside a level, the reads of all groups of
    a level (taps, weights, dL/dout) can be issued together rather than one group's after the other's.
    ``serial`` (the CPU's) is launched untiled, a thread per block of one lane, with no tile reduction (a block of
    one lane has nothing to add up): tile-free, its ranges of threads may run at once on several cores (the CPU
    keeps one tile arena per module, which two tiled launches at once would share)."""

    def sample_backward(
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
        """dL/dfeats (kernel ``sample_backward_kernel`` only) and dL/d(weights, points or locations)
        (``need_geometry``) of
        ``sample_forward_kernel``; launched tiled, one block per (query row, slice of its points) as the forward
        (``kernels.point_slice``; every gradient but the features' belongs to one point, so slices need no
        atomics), rows taken in ``order`` (see the module docstring).
        Unneeded outputs may be empty arrays. Every element of grad_weights / grad_points / grad_locs is written;
        grad_feats is added to (zero it first). Block i is ``wp.tid()``'s block + ``first``."""
        place = int(0)
        lane = int(0)
        lanes = int(1)
        if wp.static(serial):
            place = wp.tid() + first
        else:
            place, lane = wp.tid()
            place = place + first
            lanes = wp.block_dim()
        row, piece = point_slice(place, point_slices, order)
        b = row / queries_per_batch
        n_chan = grad_out.shape[1]
        n_pix = feats.shape[1]
        n_levels = shapes.shape[0]
        group_size = n_chan / num_groups
        chunk = (group_size + lanes - 1) / lanes
        zero = type(inv_w)(0.0)
        one = type(inv_w)(1.0)
        for p in range(piece, points_per_query, point_slices):
            r = row * points_per_query + p
            gp = wp.vector(zero, zero, zero)  # the point's gradient, summed over cameras
            for n in range(num_cams):
                sample = r * num_cams + n
                image = b * num_cams + n
                # vis is the same in every lane: the tile reductions below are reached by the whole block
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
                    # taps outside the level (weight 0) are redirected to one inside it: their reads are masked
                    # by m and their scatters add an exact 0 (no branch in the channel loops, see inside_taps)
                    j = inside_taps(idx)
                    m = wp.vector(wp.where(idx[0] >= 0, one, zero), wp.where(idx[1] >= 0, one, zero),
                                  wp.where(idx[2] >= 0, one, zero), wp.where(idx[3] >= 0, one, zero))
                    sx = type(inv_w)(shapes[level, 1])
                    sy = type(inv_w)(shapes[level, 0])
                    for g0 in range(0, num_groups, GROUPS_PER_REDUCTION):
                        share = wp.vector(zero, zero, zero, zero)  # this lane's share of 4 groups' weight gradients
                        for k in range(GROUPS_PER_REDUCTION):
                            g = g0 + k
                            if g < num_groups:
                                wt = weights[sample, level * num_groups + g]
                                s = wp.vector(zero, zero, zero, zero)  # taps . dL/dout over the lane's channels
                                if wp.static(lane_channel):
                                    # lanes past the group's channels read its last one and add 0
                                    c = g * group_size + wp.min(lane, group_size - 1)
                                    go = wp.where(lane < group_size, grad_out[row, c], zero)
                                    s = go * tap_channel(feats, image, j, c, zero)
                                else:
                                    c_lo = g * group_size + lane * chunk  # this lane's channels of group g
                                    c_hi = wp.min(c_lo + chunk, (g + 1) * group_size)
                                    if wp.static(scatter_features):
                                        for c in range(c_lo, c_hi):
                                            gw = wt * grad_out[row, c]
                                            wp.atomic_add(grad_feats, image, j[0], c, bw[0] * gw)
                                            wp.atomic_add(grad_feats, image, j[1], c, bw[1] * gw)
                                            wp.atomic_add(grad_feats, image, j[2], c, bw[2] * gw)
                                            wp.atomic_add(grad_feats, image, j[3], c, bw[3] * gw)
                                    if need_geometry != 0:
                                        for c in range(c_lo, c_hi):
                                            s += grad_out[row, c] * tap_channel(feats, image, j, c, zero)
                                s = wp.cw_mul(s, m)
                                share[k] = wp.dot(bw, s)
                                # d(lw)/d(xn) = W_l and d(lh)/d(yn) = H_l (align_corners=False)
                                gx += wt * (hh * (s[1] - s[0]) + lh * (s[3] - s[2])) * sx
                                gy += wt * (hw * (s[2] - s[0]) + lw * (s[3] - s[1])) * sy
                        if need_geometry != 0:
                            total = share
                            if wp.static(not serial):
                                total = wp.tile_extract(wp.tile_sum(wp.tile(share, preserve_type=True)), 0)
                            if lane == 0:
                                for k in range(GROUPS_PER_REDUCTION):
                                    if g0 + k < num_groups:
                                        grad_weights[sample, level * num_groups + g0 + k] = total[k]
                if need_geometry != 0:
                    gxy = wp.vector(gx, gy)
                    if wp.static(not serial):
                        gxy = wp.tile_extract(wp.tile_sum(wp.tile(gxy, preserve_type=True)), 0)
                    if mode == LOCATE_GIVEN:
                        if lane == 0:
                            grad_locs[sample, 0] = gxy[0]
                            grad_locs[sample, 1] = gxy[1]
                    else:
                        g3 = point_grad(cams, image, points, r, gxy[0], gxy[1], inv_w, inv_h)
                        for i in range(3):
                            gp[i] += g3[i]
            if need_geometry != 0 and mode != LOCATE_GIVEN and lane == 0:
                for i in range(3):
                    grad_points[r, i] = gp[i]

    return wp.kernel(sample_backward, enable_backward=False, name=name)


sample_backward_kernel = _backward_kernel(True, False, "sample_backward_kernel")
sample_geometry_backward_kernel = _backward_kernel(False, False, "sample_geometry_backward_kernel")
sample_geometry_lane_backward_kernel = _backward_kernel(False, True, "sample_geometry_lane_backward_kernel")
# the CPU's: untiled, one lane
sample_backward_serial_kernel = _backward_kernel(True, False, "sample_backward_serial_kernel", serial=True)
sample_geometry_backward_serial_kernel = _backward_kernel(False, False, "sample_geometry_backward_serial_kernel",
                                                          serial=True)


def _register_overloads() -> None:
    """Instantiate the generic kernels for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        a3 = wp.array3d(dtype=scalar)
        types = {"points": a2, "cams": a2, "locs": a2, "weights": a2, "grad_out": a2, "inv_w": scalar,
                 "inv_h": scalar, "depth_eps": scalar, "grad_feats": a3, "grad_weights": a2, "grad_points": a2,
                 "grad_locs": a2}
        for kernel in (sample_backward_kernel, sample_geometry_backward_kernel, sample_geometry_lane_backward_kernel,
                       sample_backward_serial_kernel, sample_geometry_backward_serial_kernel):
            # features may be stored in half precision (their gradient is summed in float32)
            register(kernel, scalar, {"feats": a3, **types}, half_storage="feats")


_register_overloads()
