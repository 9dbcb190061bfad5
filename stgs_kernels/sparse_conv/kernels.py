"""Warp kernels of the Gaussian submanifold sparse convolution: voxel keys, rulebook, gathers, scatters,
and the implicit (gather-multiply) products used on the GPU.

Terms: a Gaussian's *voxel* is ``floor((mean - pc_min) / grid_size)``; a voxel's *slot* is the lowest index of
the Gaussians in it, so slots index rows of an ``[N, C]`` table (N = B * K; rows that are no voxel's slot stay
zero). The voxels' slots are found in one of two ways: a table of every cell of the grid (the *cell table*,
``voxel_cells_kernel`` and ``cell_rulebook_kernel``: grids of up to a bound of cells), or the Gaussians sorted by
voxel key (``voxel_keys_kernel`` and ``rulebook_kernel``: a stable sort, so each key's run starts with its lowest
Gaussian). Offset o of a kernel of size k is ``(a_x * k + a_y) * k + a_z`` and points to voxel
``v + (a - (k - 1) / 2)``.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..grid_kernels import GRIDS, in_grid
from .table_kernels import row_start

# the sort keys of the voxels (see rulebook.py): int32 where the batches' cells fit, else int64; a dropped
# Gaussian's key is the type's largest value (it sorts last), passed to the kernels as ``dropped``
KEY_TYPES = (wp.int32, wp.int64)
DROPPED = {wp.int32: 2 ** 31 - 1, wp.int64: 2 ** 63 - 1}
# an empty cell of the cell table (no Gaussian's index is this large)
DROPPED_CELL = wp.constant(wp.int64(DROPPED[wp.int32]))


@wp.func
def voxel_key(grid: Any, b: int, x: int, y: int, z: int):
    """Sort key of cell (x, y, z) of batch entry b: batch-major, then the grid's linear order."""
    n = grid.shape
    return ((wp.int64(b) * wp.int64(n[0]) + wp.int64(x)) * wp.int64(n[1]) + wp.int64(y)) * wp.int64(n[2]) + wp.int64(z)


@wp.func
def voxel_of(means: wp.array2d(dtype=Any), i: int, grid: Any):
    """The voxel (x, y, z) holding Gaussian i's mean, or (-1, -1, -1) outside the grid or NaN."""
    o = grid.origin
    v = grid.voxel
    n = grid.shape
    fx = wp.floor((means[i, 0] - o[0]) / v[0])
    fy = wp.floor((means[i, 1] - o[1]) / v[1])
    fz = wp.floor((means[i, 2] - o[2]) / v[2])
    zero = type(o[0])(0.0)
    inside = fx >= zero and fy >= zero and fz >= zero  # False for NaN
    inside = inside and fx < type(o[0])(n[0]) and fy < type(o[0])(n[1]) and fz < type(o[0])(n[2])
    c = wp.vec3i(-1, -1, -1)
    if inside:
        c = wp.vec3i(int(fx), int(fy), int(fz))
    return c


@wp.func
def store_coords(coords: wp.array2d(dtype=wp.int32), i: int, c: wp.vec3i):
    """Row ``i`` of ``coords`` = the voxel ``c``."""
    coords[i, 0] = c[0]
    coords[i, 1] = c[1]
    coords[i, 2] = c[2]


@wp.kernel(enable_backward=False)
def voxel_keys_kernel(
    means: wp.array2d(dtype=Any),
    gaussians_per_batch: int,
    grid: Any,
    dropped: wp.int64,
    coords: wp.array2d(dtype=wp.int32),
    keys: wp.array(dtype=Any),
):
    """Voxel coordinates and sort key of every Gaussian (in the keys' type); ``dropped`` (sorts last) outside the
    grid or NaN."""
    i = wp.tid()
    c = voxel_of(means, i, grid)
    store_coords(coords, i, c)
    if c[0] >= 0:
        keys[i] = type(keys[0])(voxel_key(grid, i / gaussians_per_batch, c[0], c[1], c[2]))
    else:
        keys[i] = type(keys[0])(dropped)


@wp.kernel(enable_backward=False)
def voxel_cells_kernel(
    means: wp.array2d(dtype=Any),
    gaussians_per_batch: int,
    grid: Any,
    coords: wp.array2d(dtype=wp.int32),
    cells: wp.array(dtype=wp.int32),
):
    """Voxel coordinates of every Gaussian ((-1, -1, -1) outside the grid or NaN), and into the cell table
    ``cells`` (``[B X Y Z]``, by voxel key, filled with ``DROPPED[wp.int32]`` before) the lowest index of the
    Gaussians in each cell (an atomic min: on the CPU this kernel runs in one thread)."""
    i = wp.tid()
    c = voxel_of(means, i, grid)
    store_coords(coords, i, c)
    if c[0] >= 0:
        wp.atomic_min(cells, int(voxel_key(grid, i / gaussians_per_batch, c[0], c[1], c[2])), wp.int32(i))


@wp.func
def lower_bound(sorted_keys: wp.array(dtype=Any), key: wp.int64, lo: int):
    """First position at or after ``lo`` whose key is not below ``key`` (``len(sorted_keys)`` if none), for a
    ``key`` not below ``sorted_keys[lo - 1]``: galloping from ``lo`` (steps 1, 2, 4, ... while the keys stay
    below), then a binary search inside the last step, so a key a few positions on costs a few reads and
    one anywhere costs about 2 log2(N)."""
    n = sorted_keys.shape[0]
    hi = lo
    step = int(1)
    while hi < n:
        if wp.int64(sorted_keys[hi]) >= key:
            break
        lo = hi + 1
        hi = hi + step
        step = step * 2
    hi = wp.min(hi, n)
    while lo < hi:
        mid = (lo + hi) / 2
        if wp.int64(sorted_keys[mid]) < key:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.kernel(enable_backward=False)
def rulebook_kernel(
    coords: wp.array2d(dtype=wp.int32),
    cells: wp.array(dtype=wp.int32),
    sorted_keys: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int64),
    gaussians_per_batch: int,
    kernel_size: int,
    grid: Any,
    dropped: wp.int64,
    first: int,
    slot: wp.array(dtype=wp.int32),
    nbr: wp.array2d(dtype=wp.int32),
    present: wp.array2d(dtype=wp.int32),
    representative: wp.array(dtype=wp.int32),
    rows: wp.array(dtype=wp.int32),
):
    """Per (Gaussian i, kernel plane a_x): the slots of the k * k neighbouring voxels of that plane, or -1, into
    ``nbr[i, o]`` (o = ``(a_x * k + a_y) * k + a_z``) and whether there is one (1 or 0) into ``present[o, i]``
    (offset-major, for the pair ranks' scan along each offset's row); the centre plane also writes the
    Gaussian's own slot (-1 for dropped Gaussians, whose whole row is -1).

    A voxel's slot is read from the cell table ``cells`` where it is given (``voxel_cells_kernel``; then
    ``sorted_keys`` and ``order`` are empty), else searched in the stably sorted keys ``sorted_keys`` (``order`` the
    sort's permutation; the slot is the Gaussian at the start of its key's run): the plane's voxels come in
    increasing key order, all within about k grid columns of keys, so one search finds the first and each next
    one is a short gallop on from the last (instead of a search of all N keys per offset).

    The first plane's thread of i also fills row i of ``rows`` (``rows[i] = i``) and one row of
    ``representative`` (``representative[g] = g`` where Gaussian g is the slot of its voxel, else -1): row i
    from the cell table, or with the sorted keys row ``order[i]``, the Gaussian at sorted position i (a slot where
    i starts a run of one live key). Thread t is ``wp.tid() + first``."""
    tid = wp.tid() + first
    i = tid / kernel_size
    ax = tid - i * kernel_size
    r = (kernel_size - 1) / 2
    live = coords[i, 0] >= 0  # a dropped Gaussian meets no voxel
    b = i / gaussians_per_batch
    table = cells.shape[0] > 0
    if ax == 0:
        rows[i] = i
        if table:
            own = -1
            if live:
                own = cells[int(voxel_key(grid, b, coords[i, 0], coords[i, 1], coords[i, 2]))]
            representative[i] = wp.where(own == i, i, -1)
        else:
            run_start = wp.int64(sorted_keys[i]) != dropped
            if i > 0:
                run_start = run_start and sorted_keys[i - 1] != sorted_keys[i]
            g = wp.int32(order[i])
            representative[g] = wp.where(run_start, g, -1)
    x = coords[i, 0] + ax - r
    pos = int(0)
    n = sorted_keys.shape[0]
    for ay in range(kernel_size):
        y = coords[i, 1] + ay - r
        for az in range(kernel_size):
            z = coords[i, 2] + az - r
            result = -1
            if live and in_grid(grid, x, y, z):
                key = voxel_key(grid, b, x, y, z)
                if table:
                    c = cells[int(key)]
                    if wp.int64(c) != DROPPED_CELL:
                        result = c
                else:
                    pos = lower_bound(sorted_keys, key, pos)
                    if pos < n:
                        if wp.int64(sorted_keys[pos]) == key:
                            result = wp.int32(order[pos])
            o = (ax * kernel_size + ay) * kernel_size + az
            nbr[i, o] = result
            present[o, i] = wp.where(result >= 0, 1, 0)
            if ax == r and ay == r and az == r:
                slot[i] = result


@wp.func
def store_run(runs: wp.array2d(dtype=wp.int32), c: int, first: int, end: int, o: int):
    """Run ``c`` of a run table: pairs ``first:end``, all of offset ``o``."""
    runs[0, c] = first
    runs[1, c] = end
    runs[2, c] = o


@wp.kernel(enable_backward=False)
def pair_list_kernel(
    nbr: wp.array2d(dtype=wp.int32),
    rank: wp.array2d(dtype=wp.int32),
    flat: int,
    firsts: wp.array2d(dtype=wp.int32),
    pair_tile: int,
    run_a: int,
    run_b: int,
    first: int,
    pair_out: wp.array(dtype=wp.int32),
    pair_in: wp.array(dtype=wp.int32),
    tile_offset: wp.array(dtype=wp.int32),
    runs_a: wp.array2d(dtype=wp.int32),
    runs_b: wp.array2d(dtype=wp.int32),
):
    """The pair list grouped by offset, in Gaussian order within an offset, and the tables of its tiles and
    runs: per (Gaussian i, offset o) with a neighbour, pair ``p = firsts[0, o] + r`` (``r = rank[o, i] - 1``,
    ``rank`` offset-major, the inclusive count of the Gaussians up to i that have a neighbour at o; with ``flat``,
    counted over the whole table, from which ``table_kernels.row_start`` is subtracted) is (i, its neighbour's
    slot). The pair that starts a tile (r a multiple of ``pair_tile``; offsets start on whole
    tiles) writes the tile's offset; the one that starts a run of at most ``run_a`` (``run_b``) pairs writes
    that run, number ``firsts[1, o] + r / run_a`` (``firsts[2, ...]``), ending at its size or at the offset's
    padded end ``firsts[0, o + 1]``. Every run starts at a listed pair, since an offset's padding is less than
    one tile. Thread t is ``wp.tid() + first``."""
    tid = wp.tid() + first
    k3 = nbr.shape[1]
    i = tid / k3
    o = tid - i * k3
    j = nbr[i, o]
    if j >= 0:
        r = rank[o, i] - 1 - row_start(rank, flat, o)
        p = firsts[0, o] + r
        pair_out[p] = i
        pair_in[p] = j
        end = firsts[0, o + 1]
        if r % pair_tile == 0:
            tile_offset[p / pair_tile] = o
        if r % run_a == 0:
            store_run(runs_a, firsts[1, o] + r / run_a, p, wp.min(p + run_a, end), o)
        if r % run_b == 0:
            store_run(runs_b, firsts[2, o] + r / run_b, p, wp.min(p + run_b, end), o)


@wp.kernel(enable_backward=False)
def scatter_whole_rows_kernel(
    src: wp.array2d(dtype=Any),
    index: wp.array(dtype=wp.int32),
    first: int,
    dst: wp.array2d(dtype=Any),
):
    """:func:`scatter_rows_kernel` with a thread per row walking its channels (the CPU's: a thread per element
    spends more on its index arithmetic than on the add). Thread i is ``wp.tid() + first``."""
    r = wp.tid() + first
    j = index[r]
    if j >= 0 and j < dst.shape[0]:
        for c in range(src.shape[1]):
            dst[j, c] = dst[j, c] + dst.dtype(src[r, c])  # a plain read-modify-write: Warp's ``+=`` is atomic


@wp.kernel(enable_backward=False)
def gather_whole_rows_kernel(
    src: wp.array2d(dtype=Any),
    index: wp.array(dtype=wp.int32),
    first: int,
    dst: wp.array2d(dtype=Any),
):
    """:func:`gather_rows_kernel` with a thread per row walking its channels (the CPU's). Thread i is
    ``wp.tid() + first``."""
    r = wp.tid() + first
    j = index[r]
    if j >= 0 and j < src.shape[0]:
        for c in range(dst.shape[1]):
            dst[r, c] = src[j, c]
    else:
        for c in range(dst.shape[1]):
            dst[r, c] = type(src[0, 0])(0.0)


@wp.func
def row_channel(tid: int, n_chan: int):
    """(row, channel) of thread ``tid`` of a launch over rows of ``n_chan`` channels."""
    r = tid / n_chan
    return r, tid - r * n_chan


@wp.kernel(enable_backward=False)
def scatter_rows_kernel(
    src: wp.array2d(dtype=Any),
    index: wp.array(dtype=wp.int32),
    first: int,
    dst: wp.array2d(dtype=Any),
):
    """dst[index[r], c] += src[r, c] for every row r with index[r] >= 0 (one thread per (row, channel); thread i
    is ``wp.tid() + first``). A half ``src`` (the half instances) is added into a float32 ``dst``."""
    r, c = row_channel(wp.tid() + first, src.shape[1])
    j = index[r]
    if j >= 0 and j < dst.shape[0]:
        wp.atomic_add(dst, j, c, dst.dtype(src[r, c]))


@wp.kernel(enable_backward=False)
def gather_rows_kernel(
    src: wp.array2d(dtype=Any),
    index: wp.array(dtype=wp.int32),
    first: int,
    dst: wp.array2d(dtype=Any),
):
    """dst[r, c] = src[index[r], c], or 0 where index[r] < 0 (one thread per (row, channel); thread i is
    ``wp.tid() + first``)."""
    r, c = row_channel(wp.tid() + first, dst.shape[1])
    j = index[r]
    if j >= 0 and j < src.shape[0]:
        dst[r, c] = src[j, c]
    else:
        dst[r, c] = type(src[0, 0])(0.0)


@wp.func
def four_channels(first: int, step: int, count: int):
    """Channels ``first + k * step`` (k < 4) clamped into ``[0, count)``: a thread's 4 channels of a tile. A
    channel at or past ``count`` reads the last one (in bounds) and must not be written."""
    last = count - 1
    return wp.vec4i(wp.min(first, last), wp.min(first + step, last), wp.min(first + 2 * step, last),
                    wp.min(first + 3 * step, last))


def tile_threads(rows: int, *channels: int) -> int:
    """Threads of a kernel with 4 channels a thread along each of ``channels``: ``rows * prod(ceil(c / 4))``."""
    n = rows
    for c in channels:
        n *= (c + 3) // 4
    return n


@wp.kernel(enable_backward=False)
def implicit_conv_kernel(
    table: wp.array2d(dtype=Any),
    nbr: wp.array2d(dtype=wp.int32),
    rows: wp.array(dtype=wp.int32),
    weight: wp.array3d(dtype=Any),
    flip: int,
    out: wp.array2d(dtype=Any),
):
    """out[r, co] = sum over offsets o with a neighbour j = nbr[rows[r], o'] of table[j, :] @ weight[o, :, co],
    where o' = o, or the opposite offset k^3 - 1 - o when ``flip`` (the transposed convolution of the
    backward pass). Rows with rows[r] < 0 get 0.

    One thread per (row, 4 output channels ``t, t + n, t + 2n, t + 3n``, ``n = ceil(C_out / 4)``): each table
    value read serves 4 products, and neighbouring threads read neighbouring columns of the weight."""
    tid = wp.tid()
    c_out = out.shape[1]
    n = (c_out + 3) / 4
    r = tid / n
    t = tid - r * n
    k3 = nbr.shape[1]
    c_in = table.shape[1]
    co = four_channels(t, n, c_out)
    zero = type(weight[0, 0, 0])(0.0)
    acc = wp.vector(zero, zero, zero, zero)
    i = rows[r]
    if i >= 0 and i < nbr.shape[0]:
        for o in range(k3):
            oo = o
            if flip != 0:
                oo = k3 - 1 - o
            j = nbr[i, oo]
            if j >= 0 and j < table.shape[0]:
                for ci in range(c_in):
                    acc += table[j, ci] * wp.vector(weight[o, ci, co[0]], weight[o, ci, co[1]], weight[o, ci, co[2]],
                                                    weight[o, ci, co[3]])
    for k in range(4):
        if t + k * n < c_out:
            out[r, t + k * n] = acc[k]


@wp.kernel(enable_backward=False)
def weight_grad_kernel(
    x: wp.array2d(dtype=Any),
    gy: wp.array2d(dtype=Any),
    chunks: wp.array2d(dtype=wp.int32),
    grad_weight: wp.array3d(dtype=Any),
):
    """grad_weight[o, ci, co] += sum over the pairs p of a chunk (all of offset o) of x[p, ci] * gy[p, co].
    ``chunks`` ``[3, n]``: (first pair, end pair, offset o) of each chunk.

    One thread per (chunk, 4 input channels, 4 output channels), both strided like the product kernel's
    (``t + k * ceil(C / 4)``): it keeps the 4 x 4 tile of sums in registers, so each pair costs it 8 loads for
    16 products (one load per product untiled). Chunks hold a bounded number of pairs so that the big centre
    offset is split across threads."""
    tid = wp.tid()
    c_in = x.shape[1]
    c_out = gy.shape[1]
    n_in = (c_in + 3) / 4
    n_out = (c_out + 3) / 4
    per_chunk = n_in * n_out
    chunk = tid / per_chunk
    rest = tid - chunk * per_chunk
    ti = rest / n_out
    to = rest - ti * n_out
    ci = four_channels(ti, n_in, c_in)
    co = four_channels(to, n_out, c_out)
    if chunk >= chunks.shape[1]:
        return
    o = chunks[2, chunk]
    if o < 0 or o >= grad_weight.shape[0]:
        return
    zero = type(x[0, 0])(0.0)
    acc = wp.outer(wp.vector(zero, zero, zero, zero), wp.vector(zero, zero, zero, zero))
    for p in range(wp.max(chunks[0, chunk], 0), wp.min(chunks[1, chunk], wp.min(x.shape[0], gy.shape[0]))):
        acc += wp.outer(wp.vector(x[p, ci[0]], x[p, ci[1]], x[p, ci[2]], x[p, ci[3]]),
                        wp.vector(gy[p, co[0]], gy[p, co[1]], gy[p, co[2]], gy[p, co[3]]))
    for j in range(4):
        for k in range(4):
            if ti + j * n_in < c_in and to + k * n_out < c_out:
                wp.atomic_add(grad_weight, o, ti + j * n_in, to + k * n_out, acc[j, k])


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64, the voxel sums also for half features added into
    float32 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        a3 = wp.array3d(dtype=scalar)
        for key in KEY_TYPES:  # registered under (scalar, key type)
            keys = wp.array(dtype=key)
            register(voxel_keys_kernel, (scalar, key), {"means": a2, "grid": GRIDS[scalar], "keys": keys})
            register(rulebook_kernel, (scalar, key), {"grid": GRIDS[scalar], "sorted_keys": keys})
        register(voxel_cells_kernel, scalar, {"means": a2, "grid": GRIDS[scalar]})
        register(scatter_rows_kernel, scalar, {"src": a2, "dst": a2}, half_storage="src")
        register(gather_rows_kernel, scalar, {"src": a2, "dst": a2})
        register(scatter_whole_rows_kernel, scalar, {"src": a2, "dst": a2}, half_storage="src")
        register(gather_whole_rows_kernel, scalar, {"src": a2, "dst": a2})
        register(implicit_conv_kernel, scalar, {"table": a2, "weight": a3, "out": a2})
        register(weight_grad_kernel, scalar, {"x": a2, "gy": a2, "grad_weight": a3})


_register_overloads()
