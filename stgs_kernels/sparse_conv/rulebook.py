"""The rulebook of the Gaussian submanifold convolution: :class:`GaussianNeighbours` and its build
:func:`gaussian_neighbours` (Warp kernels in ``kernels.py``), the checks of its arguments, and the check that a
rulebook changed after its build still holds tables the convolution's kernels can index safely.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch
import warp as wp

from .. import _warp
from .._checks import as_dtype, check_float, compute_dtype
from .._overloads import concrete
from ..grid import MAX_AXIS_VOXELS
from . import custom_ops as ops
from . import gemm_kernels, kernels, table_kernels
from .custom_ops import PAIRS_PER_CHUNK

FLAT_SCAN_MAX = 2 ** 31 - 1  # the most flags the rank table's sums over all offsets hold (int32)
# the most cells (all batches) whose slots the build looks up in a table of every cell (4 bytes a cell, filled
# once per build, so at most 64 MB held while it runs); larger grids sort the Gaussians' voxel keys instead
CELL_TABLE_MAX = 2 ** 24


@dataclass(frozen=True)
class GaussianNeighbours:
    """Rulebook of one set of Gaussian means (reusable by every convolution over the same means).

    Attributes (N = batch * num_gaussians, k3 = kernel_size ** 3, P = number of (Gaussian, offset) pairs
    that meet an occupied voxel):
        batch, num_gaussians, kernel_size: sizes.
        grid_shape: (X, Y, Z) voxels.
        slot: ``[N]`` int32, row of the Gaussian's voxel in a voxel table: the lowest index of the Gaussians in
            that voxel; -1 for dropped Gaussians (mean outside ``pc_range`` or not finite).
        nbr: ``[N, k3]`` int32, slot of the voxel at each kernel offset from the Gaussian's voxel, or -1.
        representative: ``[N]`` int32, for each slot row the Gaussian whose voxel it is, the slot itself (-1 for
            rows that are no voxel's slot).
        pair_out, pair_in: ``[P_cap]`` int32, the pairs (Gaussian, neighbour slot), grouped by offset, each
            offset's group padded with -1 (in both) to a multiple of ``gemm_kernels.PAIR_TILE`` pairs; the
            first ``offset_bounds[-1]`` entries are listed, the rest is -1.
        tile_offset: ``[P_cap / PAIR_TILE]`` int32, the offset of each tile of listed pairs.
        chunks: ``[3, n_cap]`` int32 (first pair, end pair, offset) of runs of at most 256 (padded) pairs of one
            offset, whole tiles (the implicit path's weight gradient), the first ``firsts[1, k3]`` of them.
        gemm_chunks: the same with at most ``gemm_kernels.WEIGHT_GRAD_PAIRS`` pairs (the gemm path's), the
            first ``firsts[2, k3]``.
        rows: ``[N]`` int32 ``0 .. N - 1``.
        firsts: ``[3, k3 + 1]`` int32: the first (padded) pair of each offset and the number listed (row 0),
            the first run of each offset in ``chunks`` and their number (row 1), the same in ``gemm_chunks``
            (row 2).
        counts: ``[k3]`` int32, the pairs of each offset (unpadded).

    On CUDA the build never waits for the GPU: the counts stay on the device, and the pair lists and tables
    are sized for the most pairs the Gaussians could have (P_cap = k3 N rounded up to whole tiles); on the
    CPU they are sized exactly. The host sizes :attr:`offset_bounds` and :attr:`pair_count` are read from
    the device when asked for (on CUDA, a synchronisation).

    A rulebook may be changed after :func:`gaussian_neighbours` built it (tensors written in place, through
    ``.data`` or numpy, or fields replaced): every convolution checks the tables' dtypes, devices and shapes,
    and on the CPU also their values (in range and consistent with the pair counts), raising ``ValueError``
    for a rulebook that no longer holds; on CUDA, where reading the values back would wait for the GPU, the
    kernels read every table bounds-checked instead, so that an entry out of range contributes nothing.
    """

    batch: int
    num_gaussians: int
    kernel_size: int
    grid_shape: tuple
    slot: torch.Tensor
    nbr: torch.Tensor
    representative: torch.Tensor
    pair_out: torch.Tensor
    pair_in: torch.Tensor
    tile_offset: torch.Tensor
    chunks: torch.Tensor
    gemm_chunks: torch.Tensor
    rows: torch.Tensor
    firsts: torch.Tensor
    counts: torch.Tensor
    # offset_bounds as last read outside torch.compile and CUDA-graph capture, for a call inside them (which
    # cannot read them)
    _bounds: tuple = field(default=(), init=False, repr=False, compare=False)

    @property
    def device(self) -> torch.device:
        return self.slot.device

    @property
    def offset_bounds(self) -> tuple:
        """``k3 + 1`` ints: the (padded) pairs of offset o are ``offset_bounds[o]:offset_bounds[o + 1]``, read
        from ``firsts`` on every call (on CUDA, a synchronisation). A call traced by ``torch.compile`` or captured
        into a CUDA graph, which cannot read them, takes the ones last read outside (the CPU's build reads them):
        make one call outside first. Bounds that no longer fit the tables cannot harm a kernel (they read the
        tables bounds-checked)."""
        t = self.firsts
        if self._bounds and (torch.compiler.is_compiling() or (t.is_cuda and torch.cuda.is_current_stream_capturing())):
            return self._bounds
        bounds = tuple(t[0].tolist())
        object.__setattr__(self, "_bounds", bounds)
        return bounds

    @property
    def pair_count(self) -> int:
        """P, the number of real pairs (read from the device)."""
        return int(self.counts.sum())

    @property
    def num_pairs(self) -> int:
        return self.pair_count


def _triple(name: str, v, cast) -> tuple:
    if isinstance(v, (int, float)):
        v = (v, v, v)
    try:
        t = tuple(cast(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or 3 numbers, got {v!r}") from None
    if len(t) != 3:
        raise ValueError(f"{name} must be a number or 3 numbers, got {v!r}")
    return t


def check_grid(grid_size, pc_range) -> tuple[tuple, tuple, tuple]:
    """The grid's origin, voxel size and voxels per axis (3 each) from ``grid_size`` and ``pc_range``, or
    ``ValueError``."""
    size = _triple("grid_size", grid_size, float)
    if not all(s > 0 for s in size):
        raise ValueError(f"grid_size must be positive, got {grid_size!r}")
    try:
        rng = tuple(float(x) for x in pc_range)
    except (TypeError, ValueError):
        raise ValueError(f"pc_range must be 6 numbers [x0, y0, z0, x1, y1, z1], got {pc_range!r}") from None
    if len(rng) != 6 or not all(math.isfinite(v) for v in rng) or not all(rng[i + 3] > rng[i] for i in range(3)):
        raise ValueError(f"pc_range must be [x0, y0, z0, x1, y1, z1] with x1 > x0 etc., got {pc_range!r}")
    # GaussianFormer's spatial shape: int((max - min) / grid_size) per axis
    shape = tuple(int((rng[i + 3] - rng[i]) / size[i] + 1e-6) for i in range(3))
    if not all(s >= 1 for s in shape):
        raise ValueError(f"pc_range {pc_range!r} holds no voxel of size {grid_size!r}")
    if max(shape) > MAX_AXIS_VOXELS:
        raise ValueError(f"pc_range {pc_range!r} and grid_size {grid_size!r} give {shape} voxels per axis: at most "
                         f"{MAX_AXIS_VOXELS} fit the rulebook's 32-bit voxel coordinates")
    return rng[:3], size, shape


def check_kernel_size(kernel_size) -> int:
    """The odd cube size from ``k`` or ``(k, k, k)``, or ``ValueError``."""
    if isinstance(kernel_size, (tuple, list)):
        if len(set(kernel_size)) != 1 or len(kernel_size) != 3:
            raise ValueError(f"kernel_size must be one odd integer (a cube), got {kernel_size!r}")
        kernel_size = kernel_size[0]
    if isinstance(kernel_size, bool) or not isinstance(kernel_size, int) or kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be an odd integer >= 1, got {kernel_size!r}")
    return kernel_size


def gaussian_neighbours(means: torch.Tensor, grid_size, pc_range: Sequence[float],
                        kernel_size: int = 5) -> GaussianNeighbours:
    """Build the rulebook of a submanifold convolution over Gaussian means.

    Args:
        means: ``[B, K, 3]`` Gaussian centres (metres, same frame as ``pc_range``).
        grid_size: voxel size (one number or three).
        pc_range: ``[x0, y0, z0, x1, y1, z1]``; the grid has ``int((x1 - x0) / grid_size)`` voxels per axis
            (GaussianFormer's spatial shape), voxel index ``floor((m - x0) / grid_size)``.
        kernel_size: odd cube size (GaussianFormer: 5).

    Gaussians whose mean is outside the grid or not finite are *dropped*: they occupy no voxel, see none,
    and their convolution output is 0. Batches never see each other. Memory is O(B K k^3) int32 (on CUDA
    three ``[B K, k^3]`` tables: the neighbours and the pair lists, sized for every Gaussian at every offset so
    that the build never waits for the GPU). Reuse the result for every convolution over the same means.
    """
    k = check_kernel_size(kernel_size)
    grid = check_grid(grid_size, pc_range)
    check_means(means, grid)
    # normal tensors even under inference mode: a convolution that records its backward outside it saves them
    with torch.inference_mode(False):
        nb = _build(means, k, *grid)
    if _exact(nb.device):  # read now, where it costs nothing (torch.compile can then trace a call that needs them)
        object.__setattr__(nb, "_bounds", nb.offset_bounds)
    return nb


def check_means(means: torch.Tensor, grid: tuple) -> None:
    """``ValueError`` (``TypeError``) unless ``means`` is a float ``[B, K, 3]`` tensor whose batches of the checked
    ``grid`` (:func:`check_grid`) have 64-bit voxel keys."""
    check_float("means", means)
    if means.dim() != 3 or means.shape[-1] != 3:
        raise ValueError(f"means must have shape [B, K, 3], got {tuple(means.shape)}")
    B, shape = means.shape[0], grid[2]
    if B * shape[0] * shape[1] * shape[2] >= 2 ** 63 - 1:
        raise ValueError(f"{B} batches of a {shape} grid are more cells than the rulebook's 64-bit voxel keys number")


def call_neighbours(means: torch.Tensor, kernel_size: int, grid: tuple) -> GaussianNeighbours:
    """The rulebook of ``means`` for one convolution call that builds it and lets it go (``SubmanifoldConv3d``
    without ``neighbours=``): :func:`gaussian_neighbours` on a kernel size and grid checked before; nothing else
    sees it, so it goes to the convolution unchecked."""
    check_means(means, grid)
    return _build(means, kernel_size, *grid)


def _exact(dev: torch.device) -> bool:
    """Whether the build sizes the pair lists and tables exactly, reading the pair counts back (the CPU's,
    where that costs nothing), rather than for the most pairs the Gaussians could have (CUDA's: no wait)."""
    return dev.type == "cpu"


def _key_type(cells: int):
    """The voxel keys' Warp type for ``cells`` cells (all batches): int32 where every cell's key is below the
    dropped Gaussians' (a sort of half the radix passes of int64's), else int64."""
    return wp.int32 if cells < kernels.DROPPED[wp.int32] else wp.int64


def _voxel_slots(m: torch.Tensor, per_batch: int, grid, cells: int, scalar, coords: torch.Tensor):
    """Where the rulebook kernel finds each voxel's slot, for the means ``m [N, 3]`` in ``cells`` cells (all
    batches); writes ``coords``. Returns ``(table, sorted_keys, order, key type)``: for grids of up to
    ``CELL_TABLE_MAX`` cells the cell table (the lowest Gaussian of each cell; no sort), else the voxel keys
    sorted stably with their permutation (``kernels.py``); the unused ones empty."""
    N, dev = m.shape[0], m.device
    if cells <= CELL_TABLE_MAX:
        table = torch.full((cells,), kernels.DROPPED[wp.int32], dtype=torch.int32, device=dev)
        # not split on the CPU: the atomic min of Warp's CPU code is a plain one
        _warp.launch(concrete(kernels.voxel_cells_kernel, scalar), N, [m, per_batch, grid, coords, table], like=m)
        return table, torch.empty(0, dtype=torch.int32, device=dev), torch.empty(0, dtype=torch.int64, device=dev), \
            wp.int32
    key = _key_type(cells)
    keys = torch.empty(N, dtype=torch.int32 if key == wp.int32 else torch.int64, device=dev)
    _warp.launch(concrete(kernels.voxel_keys_kernel, (scalar, key)), N,
                 [m, per_batch, grid, kernels.DROPPED[key], coords, keys], like=m)
    sorted_keys, order = torch.sort(keys, stable=True)  # each key's run starts with its lowest Gaussian
    return torch.empty(0, dtype=torch.int32, device=dev), sorted_keys, order, key


def _build(means: torch.Tensor, k: int, origin: tuple, size: tuple, shape: tuple) -> GaussianNeighbours:
    """The rulebook of ``means [B, K, 3]`` on the checked grid (see :func:`gaussian_neighbours`)."""
    B, Kg, _ = means.shape
    N = B * Kg
    k3 = k ** 3
    dev = means.device
    dt = compute_dtype(means)
    m = as_dtype(means.detach(), dt).reshape(N, 3).contiguous()
    cells = B * shape[0] * shape[1] * shape[2]
    # the build's scratch in one allocation: the Gaussians' voxel coordinates, and the rank table: the rulebook
    # kernel's 0/1 flags (Gaussian i has a neighbour at offset o), offset-major, summed in place over the whole
    # table where its sums fit int32 (one flat scan: fast on CUDA, where a scan of each offset's row runs a block
    # a row), else along each offset's row; the kernels after it subtract the row's start
    coords, rank = torch.empty(N * (3 + k3), dtype=torch.int32, device=dev).split([3 * N, k3 * N])
    coords, rank = coords.view(N, 3), rank.view(k3, N)
    flat = int(k3 * N <= FLAT_SCAN_MAX)
    # the rulebook's per-Gaussian and per-offset tables in one allocation: kernels write every entry (the scan
    # kernel's zeros where it does not run)
    slot, nbr, representative, rows, firsts, counts = (torch.empty if N > 0 else torch.zeros)(
        N * (k3 + 3) + 3 * (k3 + 1) + k3, dtype=torch.int32, device=dev).split([N, N * k3, N, N, 3 * (k3 + 1), k3])
    nbr, firsts = nbr.view(N, k3), firsts.view(3, k3 + 1)
    sizes = (gemm_kernels.PAIR_TILE, PAIRS_PER_CHUNK, gemm_kernels.WEIGHT_GRAD_PAIRS)  # a tile, the two kinds of run
    if N > 0:
        grid = _warp.grid_arg(origin, size, shape, dt)
        scalar = wp.float64 if dt == torch.float64 else wp.float32
        table, sorted_keys, order, key = _voxel_slots(m, Kg, grid, cells, scalar, coords)
        _warp.launch(concrete(kernels.rulebook_kernel, (scalar, key)), N * k,
                     [coords, table, sorted_keys, order, Kg, k, grid, kernels.DROPPED[key], 0, slot, nbr, rank,
                      representative, rows],
                     like=m, split="first")  # every output element stored by one thread: on the CPU, on every core
        if flat:
            rank.view(-1).cumsum_(0)
        else:
            rank.cumsum_(1)
        _warp.launch(table_kernels.offset_tables_kernel, 1, [rank, flat, *sizes, counts, firsts], like=m,
                     block_dim=table_kernels.SCAN_THREADS)
    if _exact(dev):
        pairs, runs_a, runs_b = firsts[:, -1].tolist()
    else:  # every Gaussian at every offset: at most N pairs an offset, less than a tile of padding
        per_offset = -(-N // gemm_kernels.PAIR_TILE) * gemm_kernels.PAIR_TILE
        pairs = k3 * per_offset
        runs_a, runs_b = (k3 * -(-per_offset // s) for s in sizes[1:])
    lists = torch.full((2, pairs), -1, dtype=torch.int32, device=dev)
    pair_out, pair_in = lists[0], lists[1]
    # the tile and run tables in one allocation; entries past what firsts counts are never read
    tables = torch.empty(pairs // gemm_kernels.PAIR_TILE + 3 * (runs_a + runs_b), dtype=torch.int32, device=dev)
    tile_offset, chunks, gemm_chunks = tables.split([pairs // gemm_kernels.PAIR_TILE, 3 * runs_a, 3 * runs_b])
    chunks, gemm_chunks = chunks.view(3, runs_a), gemm_chunks.view(3, runs_b)
    if N > 0:
        _warp.launch(kernels.pair_list_kernel, N * k3,
                     [nbr, rank, flat, firsts, *sizes, 0, pair_out, pair_in, tile_offset, chunks, gemm_chunks],
                     like=m, split="first")
    return GaussianNeighbours(B, Kg, k, shape, slot, nbr, representative, pair_out, pair_in, tile_offset, chunks,
                              gemm_chunks, rows, firsts, counts)


def _runs(first: np.ndarray, end: np.ndarray, size: int) -> np.ndarray:
    """``[3, n]`` int64 (first pair, end pair, offset) of the runs of at most ``size`` pairs of one offset, each
    offset's pairs ``first[o]:end[o]`` cut from its start (host arrays ``[k3]``; vectorised, since a Python loop
    over thousands of runs costs milliseconds)."""
    per_offset = (end - first + size - 1) // size
    offset = np.repeat(np.arange(per_offset.size), per_offset)
    before = np.cumsum(per_offset) - per_offset  # runs of the offsets before each
    a = first[offset] + (np.arange(offset.size) - before[offset]) * size
    return np.stack([a, np.minimum(a + size, end[offset]), offset])


def _expected_tables(counts: np.ndarray) -> tuple[np.ndarray, dict]:
    """What the build makes of the pair counts ``[k3]`` (host, int64): the ``[3, k3 + 1]`` table ``firsts``
    and the listed part of ``tile_offset``, ``chunks`` and ``gemm_chunks`` (the check of a changed rulebook)."""
    tiles = -(-counts // gemm_kernels.PAIR_TILE)
    bounds = np.concatenate([[0], np.cumsum(tiles * gemm_kernels.PAIR_TILE)])
    first, end = bounds[:-1], bounds[1:]
    runs = {"chunks": _runs(first, end, PAIRS_PER_CHUNK),
            "gemm_chunks": _runs(first, end, gemm_kernels.WEIGHT_GRAD_PAIRS)}
    firsts = np.stack([bounds] + [np.concatenate([[0], np.bincount(r[2], minlength=counts.size).cumsum()])
                                  for r in runs.values()])
    return firsts, {"tile_offset": np.repeat(np.arange(counts.size), tiles), **runs}


def rulebook_tensors(nb: GaussianNeighbours) -> list:
    """The tensors of ``nb`` the custom ops take (``custom_ops.Rulebook`` order)."""
    return [getattr(nb, f) for f in ops.Rulebook._fields]


def check_rulebook(nb: GaussianNeighbours) -> None:
    """Raise ``ValueError`` unless the tables of ``nb`` are what a build gives: the sizes, and the dtypes, device
    and shapes of every table (the pair lists as long as their tiles); on the CPU also every row index in
    ``[-1, N)``, the ``firsts`` and the listed tile and run tables that the pair counts give, and tables long
    enough to hold them. On CUDA the values are not read (that would wait for the GPU): the kernels read them
    bounds-checked."""
    if torch.compiler.is_compiling():
        return

    def bad(why: str):
        return ValueError(f"the neighbours were changed after gaussian_neighbours() built them and {why}; "
                          f"build them again")

    sizes = (nb.batch, nb.num_gaussians, nb.kernel_size)
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in sizes) or nb.kernel_size % 2 == 0:
        raise bad(f"batch, num_gaussians and kernel_size {sizes} are no longer sizes")
    N, k3 = nb.batch * nb.num_gaussians, nb.kernel_size ** 3
    shapes = {"slot": (N,), "nbr": (N, k3), "representative": (N,), "rows": (N,), "firsts": (3, k3 + 1),
              "counts": (k3,)}
    for f in ops.Rulebook._fields:
        t = getattr(nb, f)
        if not isinstance(t, torch.Tensor) or t.dtype != torch.int32 or not t.is_contiguous():
            raise bad(f"{f} is not a contiguous int32 tensor")
        if t.device != nb.device:
            raise bad(f"{f} is on {t.device}, slot on {nb.device}")
        if f in shapes and tuple(t.shape) != shapes[f]:
            raise bad(f"{f} has shape {tuple(t.shape)}, not {shapes[f]}")
    tiles = nb.tile_offset.shape[0] if nb.tile_offset.dim() == 1 else -1
    for f in ("pair_out", "pair_in"):
        t = getattr(nb, f)
        if t.dim() != 1 or t.shape[0] != tiles * gemm_kernels.PAIR_TILE:
            raise bad(f"{f} has shape {tuple(t.shape)}, not the [{tiles * gemm_kernels.PAIR_TILE}] of tile_offset's "
                      f"{tiles} tiles")
    for f in ("chunks", "gemm_chunks"):
        t = getattr(nb, f)
        if t.dim() != 2 or t.shape[0] != 3:
            raise bad(f"{f} has shape {tuple(t.shape)}, not [3, n]")
    if nb.device.type != "cpu":
        return
    # tolist(), not numpy(): it also reads tensors a torch.func transform wraps
    counts = np.asarray(nb.counts.tolist(), dtype=np.int64)
    if (counts < 0).any() or (counts > N).any():
        raise bad(f"its pair counts are not in [0, {N}]")
    firsts, listed = _expected_tables(counts)
    if not np.array_equal(np.asarray(nb.firsts.tolist()), firsts):
        raise bad("firsts no longer matches the pair counts")
    P = int(firsts[0, -1])
    for f, t in (("pair_out", nb.pair_out), ("pair_in", nb.pair_in)):
        if t.dim() != 1 or t.shape[0] < P:
            raise bad(f"{f} has shape {tuple(t.shape)}, fewer than the {P} pairs listed")
    for f, want in listed.items():
        t = getattr(nb, f)
        n = want.shape[-1]
        if t.dim() != want.ndim or t.shape[:-1] != want.shape[:-1] or t.shape[-1] < n:
            raise bad(f"{f} has shape {tuple(t.shape)}, too small for the {n} entries listed")
        if not np.array_equal(np.asarray(t[..., :n].tolist()).reshape(want.shape), want):
            raise bad(f"{f} no longer matches the pair counts")
    index = torch.cat([getattr(nb, f).reshape(-1) for f in ("slot", "nbr", "representative", "rows", "pair_out",
                                                            "pair_in")])
    if index.numel():
        lo, hi = torch.stack(torch.aminmax(index)).tolist()
        if lo < -1 or hi >= N:
            raise bad(f"its row indices reach {lo if lo < -1 else hi}, outside [-1, {N})")
