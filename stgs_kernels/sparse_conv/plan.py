"""How a submanifold convolution runs, decided once from its device and options: :class:`ConvPlan` (the pattern of
``stgs_kernels._plans``: passed to the ops as ints, a variant by another plan or by :func:`override_conv_plan`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from .._plans import Plans, check_flags, check_whole, plan_args

IMPLICIT = 0
PER_OFFSET = 1
GEMM = 2
ALGORITHMS = {"implicit": IMPLICIT, "per_offset": PER_OFFSET, "gemm": GEMM}
BLOCKS_PER_SM = 8  # blocks a GEMM launch starts per multiprocessor (each loops over work items)


@dataclass(frozen=True)
class ConvPlan:
    """How a submanifold convolution runs. Every variant computes the same sums up to float summation order.

    Attributes:
        algorithm: how the products are formed: ``IMPLICIT`` (0, one Warp kernel over Gaussians and offsets),
            ``PER_OFFSET`` (1, torch matmuls per kernel offset: the CPU's) or ``GEMM`` (2, products over the
            rulebook's pair tiles in one launch: CUDA's).
        whole_rows: the row gathers and scatters run a thread per row (the CPU's: a thread per element spends more
            on its index arithmetic than on the copy; CPU only, as its scatter adds without atomics) rather than
            per (row, channel) (CUDA's).
        row_products: ``GEMM``'s products run ``pair_rows_kernels`` (a thread per 8 pairs and 8 channels, CUDA's)
            where the source rows are whole 4-vectors, rather than the tile GEMMs of ``gemm_kernels``.
        blocks_per_sm: blocks a tile-GEMM launch starts per multiprocessor on CUDA (each loops over work items).
        half_products: ``GEMM`` reads float16 / bfloat16 features as stored and multiplies them by the tile GEMMs
            (tensor cores on CUDA; ``row_products`` then applies to other dtypes only): their voxel sums rounded
            once to their dtype, the weight rounded to it (as autocast does), the products summed in float32, the
            output left in float32 for the op to round. Off (the default, the faster of the two: see
            docs/sparse_conv.md), half features are computed with in float32.
    """

    algorithm: int
    whole_rows: bool
    row_products: bool
    blocks_per_sm: int
    half_products: bool = False

    def __post_init__(self):
        check_whole(self, "algorithm", IMPLICIT, GEMM)
        check_whole(self, "blocks_per_sm", 1, 1024)
        check_flags(self, "whole_rows", "row_products", "half_products")

    def args(self) -> tuple:
        """The plan as the registered ops take it: its fields as ints, in order."""
        return plan_args(self)

    @classmethod
    def from_args(cls, args) -> "ConvPlan":
        """The plan of :meth:`args`' ints (made once per distinct tuple)."""
        return _PLANS.from_args(args)


def check_algorithm(algorithm: Optional[str]) -> None:
    """``algorithm`` must be None or a key of ``ALGORITHMS``: ``ValueError`` otherwise."""
    if algorithm is not None and algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {sorted(ALGORITHMS)} or None (the device's default), "
                         f"got {algorithm!r}")


def plan_conv(device_type: str, algorithm: Optional[str] = None) -> ConvPlan:
    """The plan of a convolution on a device of type ``device_type`` with ``algorithm`` (None: the device's
    default), made once per key, with the fields of any :func:`override_conv_plan` around the call."""
    check_algorithm(algorithm)
    return _PLANS.get(device_type, algorithm)


def _make_plan(device_type: str, algorithm: Optional[str]) -> ConvPlan:
    cpu = device_type == "cpu"
    algo = ALGORITHMS[algorithm] if algorithm is not None else PER_OFFSET if cpu else GEMM
    # half features too take the float32 row products by default (half_products is the tile-GEMM alternative)
    return ConvPlan(algorithm=algo, whole_rows=cpu, row_products=not cpu, blocks_per_sm=BLOCKS_PER_SM)


_PLANS = Plans(ConvPlan, _make_plan)


def override_conv_plan(**fields):
    """Within the block, every plan :func:`plan_conv` makes on this thread takes ``fields`` (names of
    :class:`ConvPlan`'s attributes): ``with override_conv_plan(row_products=False): ...``."""
    return _PLANS.override(**fields)
