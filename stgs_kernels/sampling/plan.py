"""How a multi-view sampling call runs, decided once from its sizes, device and options: :class:`SamplePlan` (the
pattern of ``stgs_kernels._plans``: passed to the ops as ints, a variant by another plan or by
:func:`override_sample_plan`)."""

from __future__ import annotations

from dataclasses import dataclass

from .._plans import Plans, check_flags, check_whole, plan_args

# how the backward forms the feature gradient: "scatter" (one float atomic per sample, level, tap and channel,
# in the backward kernel) or "gather" (taps counting-sorted by pixel with one integer atomic each, then summed
# per pixel and channel in chunks of the sorted taps: one write per pixel and chunk, feature_grad_kernels.py).
# Same sums, up to float summation order.
# "auto": gather on CUDA, where float atomics on the same pixels serialise; scatter on the serial CPU, where
# atomics cost nothing and the sort is extra work.
FEATURE_GRADS = ("auto", "scatter", "gather")
GATHER_CHUNK = 64  # sorted taps per chunk of the gathered feature gradient
# below this many query rows the kernels take them as they come (sorting would cost more than it saves)
ORDER_MIN_ROWS = 1024


@dataclass(frozen=True)
class SamplePlan:
    """How a sampling call runs. Every variant computes the same sums up to float summation order.

    Attributes:
        block_forward: the forward gives a thread all channels of a sample (the CPU's: projection and taps
            computed once per sample) rather than 4 channels (CUDA's layouts).
        vector_forward: with 4 channels a thread, they are 4 neighbouring channels read as one 4-vector where the
            features allow it (float32 / float64, contiguous channels, C and the groups' sizes multiples of 4;
            float16 / bfloat16 ones 8 channels a thread as one 8-vector, where those are multiples of 8), rather
            than 4 channels strided by ceil(C / 4).
        point_slices: threads (forward) and blocks (backward) per query row at most: 0, one per point (CUDA's,
            where a row's walk over its points and cameras is long and the rows alone too few to fill the GPU);
            1 (the CPU's).
        serial_backward: the backward runs the untiled one-lane kernels (the CPU's, whose launches split across
            cores) rather than a block of lanes per row.
        lane_channels: the geometry backward gives each lane one channel of every group (CUDA's, where the groups
            fit a block's lanes) rather than each lane a share of a group's channels.
        gather_feature_grad: the feature gradient is gathered per pixel from the taps sorted by pixel (CUDA's)
            rather than scattered with a float atomic per tap and channel (the CPU's).
        vector_feature_grad: the gathered feature gradient reads and writes 4-vectors where the gradient allows.
        gather_chunk: sorted taps per chunk of the gathered feature gradient.
        order_min_rows: calls of fewer query rows take them as they come rather than in ``query_order``'s
            spatial order.
        vector_backward: the backward in the forward's vector layout (``vector_backward_kernels.py``): on CUDA a
            warp per point, each lane 4 neighbouring channels (8 of half features) read as one vector, the
            groups' sums by warp shuffles (no shared memory, no barrier), and without
            ``gather_feature_grad`` the feature gradient added by each lane's 4-channel vector atomics in the same
            pass; on the CPU a thread per point. Where C and the groups' sizes are multiples of the vector and a
            group's vectors a power of two or at least 32 (else the kernels above). Off by default until a GPU
            run has timed it against the tiled kernels.
    """

    block_forward: bool
    vector_forward: bool
    point_slices: int
    serial_backward: bool
    lane_channels: bool
    gather_feature_grad: bool
    vector_feature_grad: bool
    gather_chunk: int
    order_min_rows: int
    vector_backward: bool = False

    def __post_init__(self):
        check_flags(self, "block_forward", "vector_forward", "serial_backward", "lane_channels",
                    "gather_feature_grad", "vector_feature_grad", "vector_backward")
        check_whole(self, "point_slices", 0, 2 ** 20)
        check_whole(self, "gather_chunk", 1, 2 ** 20)
        check_whole(self, "order_min_rows", 0, 2 ** 62)

    def args(self) -> tuple:
        """The plan as the registered ops take it: its fields as ints, in order."""
        return plan_args(self)

    @classmethod
    def from_args(cls, args) -> "SamplePlan":
        """The plan of :meth:`args`' ints (made once per distinct tuple)."""
        return _PLANS.from_args(args)


def check_feature_grad(feature_grad) -> str:
    """``feature_grad`` must be one of ``FEATURE_GRADS``: ``ValueError`` otherwise."""
    if feature_grad not in FEATURE_GRADS:
        raise ValueError(f"feature_grad must be one of {FEATURE_GRADS}, got {feature_grad!r}")
    return feature_grad


def plan_sample(device_type: str, feature_grad: str = "auto") -> SamplePlan:
    """The plan of a sampling call on a device of type ``device_type`` (``"meta"`` plans as CUDA) with
    ``feature_grad`` as :func:`~stgs_kernels.sample_multiview` takes it, made once per key, with the fields of any
    :func:`override_sample_plan` around the call."""
    check_feature_grad(feature_grad)
    return _PLANS.get(device_type, feature_grad)


def _make_plan(device_type: str, feature_grad: str) -> SamplePlan:
    cpu = device_type == "cpu"
    gather = feature_grad == "gather" or (feature_grad == "auto" and not cpu)
    return SamplePlan(block_forward=cpu, vector_forward=not cpu, point_slices=1 if cpu else 0, serial_backward=cpu,
                      lane_channels=not cpu, gather_feature_grad=gather, vector_feature_grad=not cpu,
                      gather_chunk=GATHER_CHUNK, order_min_rows=ORDER_MIN_ROWS)


_PLANS = Plans(SamplePlan, _make_plan)


def override_sample_plan(**fields):
    """Within the block, every plan :func:`plan_sample` makes on this thread takes ``fields`` (names of
    :class:`SamplePlan`'s attributes): ``with override_sample_plan(order_min_rows=1): ...``."""
    return _PLANS.override(**fields)
