"""How a deformable convolution runs, decided once from its device: :class:`DeformConvPlan` (the pattern of
``stgs_kernels._plans``: passed to the ops as ints, a variant by another plan or by
:func:`override_deform_conv_plan`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._plans import Plans, check_flags, check_whole, plan_args

# bytes of the column buffer of one chunk of output pixels (the products' right-hand side): large enough that
# each chunk's product fills the GPU, small enough that the buffer stays far below the whole batch's
CHUNK_BYTES = 2 ** 26
TAP_CHANNELS = 8  # channels a GPU thread takes of one tap


@dataclass(frozen=True)
class DeformConvPlan:
    """How a deformable convolution runs. Every variant computes the same sums up to float summation order.

    Attributes:
        chunk_bytes: the most bytes of a chunk's column buffer (``[images, C k^2, pixels]`` in the input's dtype:
            half precision takes twice the pixels of float32 a chunk): the output pixels are taken in chunks of
            whole images where ``C k^2 H_out W_out`` fits, else in runs of one image's pixels (at least one pixel
            a chunk).
        conv_products: the products with the weight are 1 x 1 convolutions of the columns through torch's
            convolution (the CPU's, where oneDNN's are faster than its matmul; on CUDA cuDNN's, whose float32
            products follow ``torch.backends.cudnn.allow_tf32``) rather than torch's matmul (CUDA's: cuBLAS, float32
            products following ``torch.backends.cuda.matmul.allow_tf32``, off by default, as torchvision's op).
        tap_channels: the channels of a tap's offset group that one thread reads and writes (0: all of them, one
            thread per tap, the CPU's: each range of threads is one core's); fewer give the GPU threads enough to
            fill it (a chunk has ``k^2 x pixels`` taps), the backward then adding each thread's share of the
            offsets' and mask's gradients atomically.
        channels_last: the input read channels last (a copy, unless it is laid out so), the columns ``[images,
            pixels, C k^2]`` with channels fastest, so that a warp's threads read and write neighbouring channels
            of one tap; the input's gradient either added by each tap with its offsets' and mask's gradients summed
            by a block reduction (``input_grad_atomics``, CUDA's default) or gathered per input pixel from the taps'
            corners sorted by the pixel they read, the offsets' and mask's gradients by a warp reduction: no float
            atomics, so the same sums every run (CUDA's plan under ``torch.use_deterministic_algorithms``; about as
            fast as the channels-first layout, with the sorted corners in memory besides). ``tap_channels`` then
            sets a tap's lanes (``ceil(group channels / tap_channels)`` threads, lane l taking channels l, l +
            lanes, ... or the runs of 4 channels l, l + lanes, ... with ``column_runs``), and the products are
            torch's matmul whatever ``conv_products`` says. Else the columns are ``[images, C k^2, pixels]`` as the
            input is laid out, and each tap adds into the input's gradient (plain adds in a fixed order on the CPU,
            float atomics on the GPU). Calls of 2^29 taps or more take the channels-first layout.
        input_grad_atomics: channels last: each tap adds its share of the input's gradient into the four pixels it
            reads, 4 channels a float atomic (``tap_grad_kernels.py``: one 16-byte vector atomic on sm_90), in one
            pass with the offsets' and mask's gradients, instead of the input's gradient gathered per pixel from the
            sorted corners; the sums' order then varies between runs, so never under
            ``torch.use_deterministic_algorithms``. Taken where C / groups and C / offset_groups are multiples of
            4 (else gathered).
        column_runs: channels last: a thread writes the columns of runs of 4 neighbouring channels of its tap (where
            C / groups and C / offset_groups are multiples of 4) rather than of single channels.
        tf32_convolution: float32 products on CUDA as ``conv_products`` wherever ``torch.backends.cudnn.allow_tf32``
            is on at the call (torch's default): on TF32 tensor cores, as torch's own float32 convolutions run,
            for a deformable convolution among them (``plan_deform_conv(..., as_convolution=True)``, the DCN
            layers of ``stgs.model.encoder``); elsewhere the products as ``conv_products`` says.
    """

    chunk_bytes: int
    conv_products: bool
    tap_channels: int
    channels_last: bool
    tf32_convolution: bool = False
    input_grad_atomics: bool = False
    column_runs: bool = False

    def __post_init__(self):
        check_whole(self, "chunk_bytes", 1, 2 ** 40)
        check_flags(self, "conv_products", "channels_last", "tf32_convolution", "input_grad_atomics", "column_runs")
        check_whole(self, "tap_channels", 0, 2 ** 20)

    def args(self) -> tuple:
        """The plan as the registered ops take it: its fields as ints, in order."""
        return plan_args(self)

    @classmethod
    def from_args(cls, args) -> "DeformConvPlan":
        """The plan of :meth:`args`' ints (made once per distinct tuple)."""
        return _PLANS.from_args(args)


def plan_deform_conv(device_type: str, as_convolution: bool = False) -> DeformConvPlan:
    """The plan of a deformable convolution on a device of type ``device_type``, made once per key (the device
    type, ``as_convolution``, and whether ``torch.use_deterministic_algorithms`` is on), with the fields of any
    :func:`override_deform_conv_plan` around the call.

    On CUDA the channels-last layout, its input's gradient by 4-channel atomics (under deterministic algorithms
    gathered per pixel instead: no float atomics). ``as_convolution`` (a DCN layer among torch's convolutions, as
    the encoder's): the channels-first layout instead, its float32 products at the precision torch gives its
    convolutions (``DeformConvPlan.tf32_convolution``: TF32 on CUDA by default) rather than torchvision's op's
    (its matmul's: float32), and no copies of a backbone's contiguous activations. The CPU: channels first,
    products by oneDNN's convolutions."""
    return _PLANS.get(device_type, bool(as_convolution), torch.are_deterministic_algorithms_enabled())


def _make_plan(device_type: str, as_convolution: bool, deterministic: bool) -> DeformConvPlan:
    cpu = device_type == "cpu"
    return DeformConvPlan(chunk_bytes=CHUNK_BYTES, conv_products=cpu, tap_channels=0 if cpu else TAP_CHANNELS,
                          channels_last=not cpu and (deterministic or not as_convolution),
                          tf32_convolution=as_convolution and not cpu,
                          input_grad_atomics=not deterministic and not cpu, column_runs=True)


_PLANS = Plans(DeformConvPlan, _make_plan)


def override_deform_conv_plan(**fields):
    """Within the block, every plan :func:`plan_deform_conv` makes on this thread takes ``fields`` (names of
    :class:`DeformConvPlan`'s attributes): ``with override_deform_conv_plan(chunk_bytes=2 ** 20): ...``."""
    return _PLANS.override(**fields)


def chunks(images: int, pixels: int, rows: int, chunk_elements: int):
    """The chunks ``(b0, nb, p0, n)`` (images b0 .. b0 + nb - 1, output pixels p0 .. p0 + n - 1 of each) of
    ``images`` images of ``pixels`` output pixels whose columns have ``rows`` rows, each of at most
    ``chunk_elements`` column elements (or one pixel's column, where that is more)."""
    per_image = rows * pixels
    if per_image <= chunk_elements:
        nb = max(1, chunk_elements // per_image)
        for b0 in range(0, images, nb):
            yield b0, min(nb, images - b0), 0, pixels
        return
    n = max(1, chunk_elements // rows)
    for b0 in range(images):
        for p0 in range(0, pixels, n):
            yield b0, 1, p0, min(n, pixels - p0)
