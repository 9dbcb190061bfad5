"""Warp tile kernel of the rulebook's per-offset tables: where each offset's pairs, and its runs of pairs, start.

The rulebook (``rulebook.py``) lists its pairs grouped by kernel offset, each offset's group padded with -1 to
whole tiles of the GEMM kernels, and cuts each group into runs of at most a given number of pairs (the weight
gradients' work items). Where a group or run starts depends on the pair counts of every offset before it: an
exclusive prefix sum over the offsets, which this kernel computes on the device, so that the build never reads
the counts back to the host.
"""

from __future__ import annotations

import warp as wp

SCAN_THREADS = 128  # threads of the one block (one offset per thread and step)
LAUNCH_BLOCK_DIM = SCAN_THREADS


@wp.func
def runs(count: int, size: int):
    """How many runs of at most ``size`` items hold ``count`` items."""
    return (count + size - 1) / size


@wp.func
def row_start(rank: wp.array2d(dtype=wp.int32), flat: int, o: int):
    """What ``rank`` counts before offset o's row: 0 for a scan along each row, the previous row's last entry for
    a scan of the whole table (``flat``)."""
    start = int(0)
    if flat != 0 and o > 0:
        start = rank[o - 1, rank.shape[1] - 1]
    return start


@wp.kernel(enable_backward=False)
def offset_tables_kernel(
    rank: wp.array2d(dtype=wp.int32),
    flat: int,
    pair_tile: int,
    run_a: int,
    run_b: int,
    counts: wp.array(dtype=wp.int32),
    firsts: wp.array2d(dtype=wp.int32),
):
    """One block: from ``rank [k3, N]`` (inclusive counts of the pairs of offset o up to each Gaussian, so
    ``rank[o, N - 1]`` is offset o's pair count; with ``flat``, counts over the whole table, see
    :func:`row_start`) writes ``counts[o]`` and the ``[3, k3 + 1]`` table ``firsts``:

    - row 0: first (padded) pair of each offset, each offset's group padded to a multiple of ``pair_tile``;
    - rows 1, 2: first run of each offset, its padded group cut into runs of at most ``run_a`` (``run_b``) pairs;

    entry k3 of each row is the total (padded pairs, runs). The block walks the offsets ``wp.block_dim()`` at a
    time (one on the CPU), carrying the sums so far."""
    _block, lane = wp.tid()
    k3 = rank.shape[0]
    last = rank.shape[1] - 1
    step = wp.block_dim()
    carry_pairs = int(0)
    carry_a = int(0)
    carry_b = int(0)
    for start in range(0, k3, step):
        o = start + lane
        padded = int(0)
        if o < k3:
            c = rank[o, last] - row_start(rank, flat, o)
            counts[o] = c
            padded = runs(c, pair_tile) * pair_tile
        pairs = wp.tile_scan_inclusive(wp.tile(padded))
        runs_a = wp.tile_scan_inclusive(wp.tile(runs(padded, run_a)))
        runs_b = wp.tile_scan_inclusive(wp.tile(runs(padded, run_b)))
        # every thread takes its sums and the step's totals (block-wide operations, outside the branch)
        mine = wp.vec3i(wp.untile(pairs), wp.untile(runs_a), wp.untile(runs_b))
        if o < k3:
            # inclusive sums: entry o + 1 is where the next offset starts
            firsts[0, o + 1] = carry_pairs + mine[0]
            firsts[1, o + 1] = carry_a + mine[1]
            firsts[2, o + 1] = carry_b + mine[2]
        carry_pairs = carry_pairs + pairs[step - 1]
        carry_a = carry_a + runs_a[step - 1]
        carry_b = carry_b + runs_b[step - 1]
    if lane == 0:
        firsts[0, 0] = 0
        firsts[1, 0] = 0
        firsts[2, 0] = 0
