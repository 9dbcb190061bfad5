"""How a splat call runs, decided once from its sizes, device and options: :class:`SplatPlan`.

A call's tensors never enter a plan: :func:`plan_splat` decides from the batch size, the Gaussian and channel counts,
the grid's shape, the mode, the device and the options, keeps the plan per distinct key (a bounded cache) and the
registered ops take it as a tuple of ints (:meth:`SplatPlan.args`). Tests and benchmarks run a variant by passing
another plan (``plan=`` of the public functions) or by :func:`override_plan`, which every plan made inside it
takes (the way into calls that do not pass arguments through, such as the ``compat`` aggregators).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from .. import _cpu_split
from .._plans import Plans, check_flags, check_whole, plan_args
from ..grid import GridSpec
from .gather_kernels import gather_block

CHUNK_CPU = 256
CHUNK_CUDA = 64
MAX_CHUNK = 2 ** 20  # voxels per work item at most: chunk arithmetic stays inside the kernels' 32-bit ints
ALGORITHMS = ("auto", "scatter", "gather")
# the gathering forward's tiles (voxels per axis) and the most tiles a Gaussian it bins may meet (a box of s
# voxels meets at most ceil((s - 1) / 4) + 1 tiles per axis); larger Gaussians are scattered on top.
# CUDA: the tile lists are allocated for K * max_tiles entries (no host sync to learn the true total), so the
# bound is what GATHER_LIST_ENTRIES (64 MB of int32) allows for K Gaussians, between GATHER_MAX_TILES (27:
# every box of up to 9 voxels per axis) and GATHER_MAX_TILES_CUDA (1024: e.g. boxes of 61 x 61 x 13 voxels).
# The scatter of a large Gaussian adds every channel of every voxel of its box with atomics, where the gather
# sums it in registers once per voxel of its tiles, so binning it is cheaper as long as the lists fit.
# CPU: boxes of up to 17 voxels per axis (125 tiles); the scatter that takes the larger ones adds into a copy of
# the whole grid per core there, which costs more than summing their tiles
GATHER_TILE = 4
GATHER_MAX_TILES = 27
GATHER_MAX_TILES_CUDA = 1024
GATHER_LIST_ENTRIES = 2 ** 24
GATHER_MAX_TILES_CPU = 125
MAX_SCATTER_GROUPS = 32  # threads per chunk of the scattering forward at most (a warp)


@dataclass(frozen=True)
class SplatPlan:
    """How a splat call runs. Every variant computes the same sums up to float summation order.

    Attributes:
        chunk_size: voxels per work item of the scattering passes and of the backward, in ``[1, 2**20]``.
        tile: voxels per axis of the gathering forward's tiles (4), or 0: the forward scatters every Gaussian.
        max_tiles: with ``tile``, the most tiles a Gaussian the gathering forward bins may meet (larger ones are
            scattered on top).
        scatter_groups: threads per chunk of the scattering forward, 1 to 32, at most one per summed channel (CUDA:
            one per channel, so that neighbouring threads write neighbouring channels; the CPU: 1).
        wide_backward: the backward in one pass that sums the feature gradient of up to 24 channels in registers
            beside the geometry's; otherwise (and for more channels) the two-pass paths below.
        fused_feature_grad: where the one pass does not run, the geometry pass also adds the feature gradient per
            voxel (the CPU's) instead of a second pass with a thread per chunk and channel (CUDA's).
        backward_inputs_in_kernel: the backward's sums zeroed and the output gradient's rows padded by one kernel
            (CUDA: one launch where torch would issue up to four) rather than by torch (the CPU's).
        row_channels: channels a thread of the per-channel kernels takes (the weights' backward, the probabilistic
            finish): 0, all of its row (the CPU's: no index arithmetic per channel), or that many (CUDA's 1: its
            threads then read and write a row side by side).
    """

    chunk_size: int
    tile: int
    max_tiles: int
    scatter_groups: int
    wide_backward: bool
    fused_feature_grad: bool
    backward_inputs_in_kernel: bool
    row_channels: int

    def __post_init__(self):
        check_whole(self, "chunk_size", 1, MAX_CHUNK)
        check_whole(self, "scatter_groups", 1, MAX_SCATTER_GROUPS)
        check_whole(self, "row_channels", 0, MAX_CHUNK)
        if self.tile not in (0, GATHER_TILE):
            raise ValueError(f"SplatPlan.tile must be 0 (scatter) or {GATHER_TILE} (gather), got {self.tile!r}")
        check_whole(self, "max_tiles", 1 if self.tile else 0, 2 ** 31 - 1)
        check_flags(self, "wide_backward", "fused_feature_grad", "backward_inputs_in_kernel")

    def args(self) -> tuple:
        """The plan as the registered ops take it: its fields as ints, in order."""
        return plan_args(self)

    @classmethod
    def from_args(cls, args) -> "SplatPlan":
        """The plan of :meth:`args`' ints (made once per distinct tuple)."""
        return _PLANS.from_args(args)


def override_plan(**fields):
    """Within the block, every plan :func:`plan_splat` makes on this thread takes ``fields`` (names of
    :class:`SplatPlan`'s attributes) instead of its own choices: ``with override_plan(wide_backward=False): ...``.
    Nested blocks add to the outer ones' fields."""
    return _PLANS.override(**fields)


def check_chunk_size(chunk_size) -> None:
    """``chunk_size`` must be None or an integer in ``[1, 2**20]``: ``ValueError`` otherwise."""
    import numbers

    if chunk_size is not None and (isinstance(chunk_size, bool) or not isinstance(chunk_size, numbers.Integral)
                                   or not 1 <= chunk_size <= MAX_CHUNK):
        raise ValueError(f"chunk_size must be an integer in [1, {MAX_CHUNK}] (voxels per work item), "
                         f"got {chunk_size!r}")


def check_algorithm(algorithm) -> None:
    """``algorithm`` must be one of ``ALGORITHMS``: ``ValueError`` otherwise."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")


def plan_splat(batch: int, gaussians: int, channels: int, grid: GridSpec, probabilistic: bool, device_type: str,
               chunk_size: Optional[int] = None, algorithm: str = "auto") -> SplatPlan:
    """The plan of a splat of ``batch`` x ``gaussians`` Gaussians of ``channels`` features into ``grid`` on a device
    of type ``device_type`` (``"cpu"``, ``"cuda"``; ``"meta"`` plans as CUDA), ``chunk_size`` and ``algorithm`` as
    the public functions take them; made once per distinct key (and per CPU thread count, which ``"auto"``
    reads), with the fields of any :func:`override_plan` around the call."""
    check_chunk_size(chunk_size)
    check_algorithm(algorithm)
    threads = _cpu_split.cpu_threads() if device_type == "cpu" else 0
    return _PLANS.get(int(batch), int(gaussians), int(channels), tuple(grid.shape), bool(probabilistic), device_type,
                      None if chunk_size is None else int(chunk_size), algorithm, threads)


def _make_plan(batch, gaussians, channels, shape, probabilistic, device_type, chunk_size, algorithm,
               threads) -> SplatPlan:
    cpu = device_type == "cpu"
    tile, max_tiles = forward_tiles(algorithm, device_type, threads, batch * gaussians, shape, batch,
                                    channels + (2 if probabilistic else 0))
    return SplatPlan(
        chunk_size=int(chunk_size) if chunk_size is not None else CHUNK_CPU if cpu else CHUNK_CUDA,
        tile=tile, max_tiles=max_tiles,
        scatter_groups=1 if cpu else max(1, min(channels + (2 if probabilistic else 0), MAX_SCATTER_GROUPS)),
        wide_backward=True, fused_feature_grad=cpu, backward_inputs_in_kernel=not cpu, row_channels=0 if cpu else 1)


def forward_tiles(algorithm: str, device_type: str, threads: int, gaussians: int, shape, batch: int,
                  width: int) -> tuple[int, int]:
    """``(tile, max_tiles)`` of the forward: ``(0, 0)`` scatters every Gaussian. ``"auto"`` gathers on CUDA (no
    float atomics; each output stored once) and on a CPU of several cores (``threads``), where ranges of voxels
    sum at once, each element stored by one thread; on one core it scatters, which then has no atomics to save
    and evaluates each Gaussian's voxels once, without binning. The gather also falls back to the scatter where
    its thread or list indices would leave int32 (``gaussians``: all batches'; ``width``: the summed channels)."""
    if algorithm == "scatter" or (algorithm == "auto" and device_type == "cpu" and threads == 1):
        return 0, 0
    tiles = num_tiles(shape, GATHER_TILE, batch)
    max_tiles = gather_max_tiles(device_type, gaussians)
    if tiles * GATHER_TILE ** 3 * gather_blocks(width) >= 2 ** 31 or gaussians * max_tiles >= 2 ** 31:
        return 0, 0
    return GATHER_TILE, max_tiles


_PLANS = Plans(SplatPlan, _make_plan)


def gather_max_tiles(device_type: str, gaussians: int) -> int:
    """The most tiles a Gaussian the gathering forward bins may meet, for ``gaussians`` Gaussians (all batches)
    on a device of type ``device_type`` (see ``GATHER_MAX_TILES`` above)."""
    if device_type == "cpu":
        return GATHER_MAX_TILES_CPU
    return max(GATHER_MAX_TILES, min(GATHER_MAX_TILES_CUDA, GATHER_LIST_ENTRIES // max(1, int(gaussians))))


def num_tiles(shape, tile: int, batch: int) -> int:
    """Tiles of ``tile`` voxels per axis covering ``batch`` grids of ``shape`` (``gather_kernels.tiles_per_axis``)."""
    return batch * (-(-int(shape[0]) // tile)) * (-(-int(shape[1]) // tile)) * (-(-int(shape[2]) // tile))


def gather_blocks(channels: int) -> int:
    """Channel blocks the gathering kernel runs per voxel (``gather_kernels.gather_block`` channels each)."""
    return -(-int(channels) // gather_block(channels))


def weight_width(channels: int) -> int:
    """Channels of the weights tensor for ``channels`` weight channels: whole blocks of the gathering kernel."""
    return gather_blocks(channels) * gather_block(channels)
