"""Warp kernels of the gathering forward splat: Gaussians binned into voxel tiles, each voxel summing its tile's.

The grid is cut into cubic *tiles* of ``tile`` voxels per axis (the last ones along an axis may be partial),
numbered per batch entry x-major, z fastest: ``t = b * tiles_per_batch + (tx * nty + ty) * ntz + tz``
(:func:`tile_index`). A
Gaussian whose support box (from ``support_kernels.support_kernel``) meets at most ``max_tiles`` tiles is *binned*: its
index is listed under every tile its box meets (``tile_bins_kernel``, a count pass and a fill pass around a
``cumsum``). The lists of all tiles are stored back to back in ``lists``,
tile t's at ``[tile_end[t] - tile_count[t], tile_end[t])`` (``tile_end`` the inclusive prefix sum of the counts).
Every voxel then sums the Gaussians of its tile's list whose box holds it, in registers, and stores the sums
(each output element written once, no atomics). A Gaussian meeting more tiles is left to the scattering kernel
(``scatter_kernels.splat_forward_kernel``), which adds it on top with atomics; ``large_chunks`` holds its chunk count
(0 for every binned or empty Gaussian) for that kernel's prefix sum.

The sums are the scattering kernel's (same terms, same ``g``), up to float summation order (a list's order is
the order in which threads claimed its places).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..constants import LOG_CLAMP
from ..grid_kernels import GRIDS, cell_centre, cell_index, in_grid
from .scatter_kernels import quadratic_form


@wp.func
def tiles_per_axis(grid: Any, tile: int):
    """How many tiles of ``tile`` voxels cover each axis of the grid."""
    return wp.vec3i((grid.shape[0] + tile - 1) / tile, (grid.shape[1] + tile - 1) / tile,
                    (grid.shape[2] + tile - 1) / tile)


@wp.func
def tile_index(nt: wp.vec3i, b: int, tx: int, ty: int, tz: int):
    """Number of tile (tx, ty, tz) of batch entry b, with ``nt`` tiles per axis."""
    return ((b * nt[0] + tx) * nt[1] + ty) * nt[2] + tz


@wp.func
def tile_range(first: int, size: int, tile: int):
    """First and last tile index along an axis met by the box ``first .. first + size - 1`` (size >= 1)."""
    return wp.vec2i(first / tile, (first + size - 1) / tile)


@wp.func
def tiles_met(box: wp.array2d(dtype=wp.int32), n: int, tile: int):
    """Tile ranges ``(lo, hi)`` per axis met by Gaussian n's box and their count (0 for an empty box)."""
    rx = wp.vec2i(0, -1)
    ry = wp.vec2i(0, -1)
    rz = wp.vec2i(0, -1)
    count = int(0)
    if box[n, 3] > 0 and box[n, 4] > 0 and box[n, 5] > 0:
        rx = tile_range(box[n, 0], box[n, 3], tile)
        ry = tile_range(box[n, 1], box[n, 4], tile)
        rz = tile_range(box[n, 2], box[n, 5], tile)
        count = (rx[1] - rx[0] + 1) * (ry[1] - ry[0] + 1) * (rz[1] - rz[0] + 1)
    return rx, ry, rz, count


@wp.kernel(enable_backward=False)
def tile_bins_kernel(
    box: wp.array2d(dtype=wp.int32),
    chunks: wp.array(dtype=wp.int64),
    gaussians_per_batch: int,
    grid: Any,
    tile: int,
    max_tiles: int,
    fill: int,
    tile_count: wp.array(dtype=wp.int32),
    tile_end: wp.array(dtype=wp.int32),
    cursor: wp.array(dtype=wp.int32),
    large_chunks: wp.array(dtype=wp.int64),
    lists: wp.array(dtype=wp.int32),
):
    """Both passes of the binning, one thread per Gaussian. ``fill == 0``: count a binned Gaussian in every tile
    its box meets (``tile_count``), and write every Gaussian's ``large_chunks`` (its ``chunks``, the count of its
    work items, where it is left to the scatter, else 0). ``fill == 1`` (``tile_end`` the
    inclusive prefix sum of the counts): list a binned Gaussian in every tile its box meets, at the next free
    place of that tile's list (``cursor`` counts them from 0). Arrays a pass does not use may be empty."""
    n = wp.tid()
    rx, ry, rz, count = tiles_met(box, n, tile)
    if fill == 0:
        large_chunks[n] = wp.where(count > max_tiles, chunks[n], wp.int64(0))
    if count > 0 and count <= max_tiles:
        nt = tiles_per_axis(grid, tile)
        b = n / gaussians_per_batch
        for tx in range(rx[0], rx[1] + 1):
            for ty in range(ry[0], ry[1] + 1):
                for tz in range(rz[0], rz[1] + 1):
                    t = tile_index(nt, b, tx, ty, tz)
                    if fill == 0:
                        wp.atomic_add(tile_count, t, 1)
                    else:
                        place = wp.atomic_add(cursor, t, 1)
                        lists[tile_end[t] - tile_count[t] + place] = n


def _splat_gather_kernel(block: int, name: str):
    """The summing kernel for blocks of ``block`` channels (a compile-time width): ``splat_gather_kernel`` (4),
    ``splat_gather_20_kernel`` (20, for GaussianFormer's 18 channels and the probabilistic mode's 20: each voxel
    evaluates its Gaussians once for all channels instead of once per block of 4) and ``splat_gather_wide_kernel``
    (24, for 21 to 24 channels and blocks of more)."""

    def splat_gather(
        means: wp.array2d(dtype=Any),
        inv_cov: wp.array2d(dtype=Any),
        feats: wp.array2d(dtype=Any),
        geo_opacity: wp.array(dtype=Any),
        box: wp.array2d(dtype=Any),
        lists: wp.array(dtype=wp.int32),
        tile_count: wp.array(dtype=wp.int32),
        tile_end: wp.array(dtype=wp.int32),
        grid: Any,
        tile: int,
        with_log: int,
        first: int,
        lin: wp.array3d(dtype=Any),
        log_t: wp.array2d(dtype=Any),
    ):
        """lin[b, v, c] = sum over the listed Gaussians n of v's tile whose box holds v of g_n(v) F[n, c] (and
        log_t[b, v] the sum of log(max(1 - o_n g_n(v), LOG_CLAMP)) when ``with_log``), stored, not added, for the
        ``C = lin.shape[2]`` channels.

        Each Gaussian's values are read as vectors: ``means`` as one 3-vector per row, ``inv_cov`` one 6-vector,
        ``box`` one 6-vector of int32 and ``feats`` (the weights, padded with zeros to whole blocks of ``block``
        channels) one ``block``-vector per channel block, so each scalar is one load at a fixed offset from its
        row (a scalar array's index costs a multiply by its run-time stride per channel). (Read as 4-vectors,
        which Warp loads 16 bytes at a time on CUDA, the weights cost this kernel more registers and
        instructions than they save: the threads of a warp read the same Gaussian's row, one broadcast.)

        One thread per (tile, voxel of the tile, block of ``block`` channels), the channel block fastest, so that
        the threads of a warp walk one tile's list together (its Gaussians' parameters are read once per warp).
        Thread i is ``wp.tid() + first`` (the CPU runs ranges of threads at once)."""
        tid = wp.tid() + first
        n_chan = lin.shape[2]
        blocks = (n_chan + wp.static(block) - 1) / wp.static(block)
        per_tile = tile * tile * tile
        cell = tid / blocks
        blk = tid - cell * blocks
        c0 = blk * wp.static(block)
        t = cell / per_tile
        local = cell - t * per_tile
        nt = tiles_per_axis(grid, tile)
        tz = t % nt[2]
        ty = (t / nt[2]) % nt[1]
        tx = (t / (nt[2] * nt[1])) % nt[0]
        b = t / (nt[2] * nt[1] * nt[0])
        ix = tx * tile + local / (tile * tile)
        iy = ty * tile + (local / tile) % tile
        iz = tz * tile + local % tile
        if not in_grid(grid, ix, iy, iz):
            return
        zero = type(grid.voxel[0])(0.0)
        half = type(grid.voxel[0])(0.5)
        one = type(grid.voxel[0])(1.0)
        log_here = with_log != 0 and c0 == 0
        acc = wp.vector(dtype=type(zero), length=wp.static(block))
        acc_log = zero
        cx = cell_centre(grid, 0, ix)
        cy = cell_centre(grid, 1, iy)
        cz = cell_centre(grid, 2, iz)
        for k in range(tile_end[t] - tile_count[t], tile_end[t]):
            n = lists[k]
            bx = box[n, 0]
            # inside the box along every axis: 0 <= i - first < size, one comparison of the least margin
            ox = ix - bx[0]
            oy = iy - bx[1]
            oz = iz - bx[2]
            margin = wp.min(wp.min(wp.min(ox, oy), oz), wp.min(wp.min(bx[3] - 1 - ox, bx[4] - 1 - oy), bx[5] - 1 - oz))
            if margin >= 0:
                m = means[n, 0]
                a = inv_cov[n, 0]
                dx = cx - m[0]
                dy = cy - m[1]
                dz = cz - m[2]
                q = quadratic_form(a[0], a[1], a[2], a[3], a[4], a[5], dx, dy, dz)
                g = wp.exp(-half * q)
                f = feats[n, blk]
                # in place, element by element: a new vector bound inside the branch would be selected against
                # the old one, element by element, on every list entry
                for j in range(wp.static(block)):
                    acc[j] = acc[j] + g * f[j]
                if log_here:
                    acc_log += wp.log(wp.max(one - geo_opacity[n] * g, type(one)(LOG_CLAMP)))
        v = cell_index(grid, ix, iy, iz)
        for j in range(wp.static(block)):
            if c0 + j < n_chan:
                lin[b, v, c0 + j] = acc[j]
        if c0 == 0:
            log_t[b, v] = acc_log

    return wp.kernel(splat_gather, enable_backward=False, name=name)


GATHER_BLOCK = 4
GATHER_BLOCK_20 = 20
GATHER_WIDE_BLOCK = 24
splat_gather_kernel = _splat_gather_kernel(GATHER_BLOCK, "splat_gather_kernel")
splat_gather_20_kernel = _splat_gather_kernel(GATHER_BLOCK_20, "splat_gather_20_kernel")
splat_gather_wide_kernel = _splat_gather_kernel(GATHER_WIDE_BLOCK, "splat_gather_wide_kernel")


# the summing kernel of each block width
SUMMING_KERNELS = {GATHER_BLOCK: splat_gather_kernel, GATHER_BLOCK_20: splat_gather_20_kernel,
                   GATHER_WIDE_BLOCK: splat_gather_wide_kernel}


# a support box (first voxel and size per axis) read as one vector
BOX = wp.types.vector(6, wp.int32)


def gather_block(channels: int) -> int:
    """Channels a summing thread holds: 4 up to 4 channels, 20 up to 20 (one block for GaussianFormer's 18 channels
    and the probabilistic mode's 20, the rows the backward reads a sixth narrower than 24), else 24."""
    if channels <= GATHER_BLOCK:
        return GATHER_BLOCK
    return GATHER_BLOCK_20 if channels <= GATHER_BLOCK_20 else GATHER_WIDE_BLOCK


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        register(tile_bins_kernel, scalar, {"grid": GRIDS[scalar]})
        rows = {"means": wp.array2d(dtype=wp.types.vector(3, scalar)),
                "inv_cov": wp.array2d(dtype=wp.types.vector(6, scalar)),
                "box": wp.array2d(dtype=BOX)}
        for width, kernel in SUMMING_KERNELS.items():
            register(kernel, scalar,
                     {**rows, "feats": wp.array2d(dtype=wp.types.vector(width, scalar)), "geo_opacity": a1,
                      "grid": GRIDS[scalar], "lin": wp.array3d(dtype=scalar), "log_t": a2})


_register_overloads()
