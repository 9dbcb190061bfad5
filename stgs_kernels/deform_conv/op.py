"""The modulated deformable 2D convolution (DCNv2): the public function :func:`deform_conv2d` with its checks and
the module :class:`DeformConv2d`, around the registered ops of ``custom_ops.py`` (Warp kernels in ``kernels.py``).

Signature, layouts and results are those of ``torchvision.ops.deform_conv2d`` (which mmcv's
``ModulatedDeformConv2d`` shares), so either drops in for the other. The convolution is computed without an im2col
buffer of the whole batch: the output pixels are taken in chunks, each chunk's bilinear columns written by a Warp
kernel into one reused buffer and multiplied with the weight by torch (on CUDA cuBLAS's matmul: tensor cores in
float16 / bfloat16 and, where ``torch.backends.cuda.matmul.allow_tf32`` says so, in float32; on the CPU oneDNN's
1 x 1 convolution).
"""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import nn

from .._checks import check_float
from .._warp import HALF_DTYPES
from . import custom_ops as ops
from .plan import DeformConvPlan, plan_deform_conv


def _pair(name: str, v, least: int) -> tuple:
    """``v`` (an int or a pair of ints) as a pair, each at least ``least``: ``ValueError`` naming it otherwise."""
    pair = (v, v) if isinstance(v, int) and not isinstance(v, bool) else tuple(v) if isinstance(v, (tuple, list)) \
        else None
    if pair is None or len(pair) != 2 or not all(isinstance(p, int) and not isinstance(p, bool) for p in pair):
        raise ValueError(f"{name} must be an int or a pair of ints, got {v!r}")
    if min(pair) < least:
        raise ValueError(f"{name} must be at least {least}, got {v!r}")
    return pair


def _check(input, offset, weight, bias, mask, stride, padding, dilation):
    """The call's sizes checked: (stride, padding, dilation, offset groups)."""
    for name, t in (("input", input), ("offset", offset), ("weight", weight), ("bias", bias), ("mask", mask)):
        if t is not None:
            check_float(name, t)
    for name, t in (("input", input), ("offset", offset), ("weight", weight), ("mask", mask)):
        if t is not None and t.dim() != 4:
            raise ValueError(f"{name} must be 4-D, got shape {tuple(t.shape)}")
    if bias is not None and bias.shape != (weight.shape[0],):
        raise ValueError(f"bias must be [out_channels] = [{weight.shape[0]}], got {tuple(bias.shape)}")
    for name, t in (("offset", offset), ("weight", weight), ("bias", bias), ("mask", mask)):
        if t is not None and t.device != input.device:
            raise ValueError(f"{name} is on {t.device}, input on {input.device}: all must be on one device")
    for name, t in (("weight", weight), ("bias", bias)):
        if t is not None and t.dtype != input.dtype:
            raise TypeError(f"{name} is {t.dtype}, input {input.dtype}: input, weight and bias must share a dtype "
                            f"(under torch.autocast they are cast to its dtype)")
    stride, padding, dilation = _pair("stride", stride, 1), _pair("padding", padding, 0), _pair("dilation", dilation, 1)
    B, C, H, W = input.shape
    Cout, cg_in, kh, kw = weight.shape
    if cg_in == 0 or kh == 0 or kw == 0 or Cout == 0:
        raise ValueError(f"weight must be [out_channels, in_channels / groups, kh, kw] of nonzero sizes, got "
                         f"{tuple(weight.shape)}")
    if C % cg_in:
        raise ValueError(f"input's {C} channels are not a multiple of weight.shape[1] = {cg_in} (in_channels / groups)")
    groups = C // cg_in
    if Cout % groups:
        raise ValueError(f"out_channels = {Cout} must be a multiple of groups = {groups}")
    K = kh * kw
    if offset.shape[1] == 0 or offset.shape[1] % (2 * K):
        raise ValueError(f"offset must have 2 * offset_groups * kh * kw channels (a multiple of {2 * K}), got "
                         f"{offset.shape[1]}")
    G = offset.shape[1] // (2 * K)
    if C % G:
        raise ValueError(f"input's {C} channels are not a multiple of offset_groups = {G}")
    Ho = (H + 2 * padding[0] - dilation[0] * (kh - 1) - 1) // stride[0] + 1
    Wo = (W + 2 * padding[1] - dilation[1] * (kw - 1) - 1) // stride[1] + 1
    if Ho <= 0 or Wo <= 0:
        raise ValueError(f"the kernel ({kh} x {kw}, dilation {dilation}) does not fit the padded input ({H} x {W}, "
                         f"padding {padding})")
    if tuple(offset.shape) != (B, 2 * G * K, Ho, Wo):
        raise ValueError(f"offset must be [B, 2 * offset_groups * kh * kw, H_out, W_out] = "
                         f"{[B, 2 * G * K, Ho, Wo]}, got {list(offset.shape)}")
    if mask is not None and tuple(mask.shape) != (B, G * K, Ho, Wo):
        raise ValueError(f"mask must be [B, offset_groups * kh * kw, H_out, W_out] = {[B, G * K, Ho, Wo]}, got "
                         f"{list(mask.shape)}")
    if max(input.numel(), B * C * K * Ho * Wo, offset.numel()) >= 2 ** 31:
        raise ValueError("deform_conv2d takes fewer than 2^31 input elements and taps a call; split the batch")
    return stride, padding, dilation, G


def deform_conv2d(input: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor,
                  bias: Optional[torch.Tensor] = None, stride=1, padding=0, dilation=1,
                  mask: Optional[torch.Tensor] = None, *, plan: Optional[DeformConvPlan] = None) -> torch.Tensor:
    """Modulated deformable 2D convolution (DCNv2; DCNv1 without ``mask``), as ``torchvision.ops.deform_conv2d``.

    ``out[b, o, p] = bias[o] + sum over c in o's group, kernel taps k of weight[o, c, k] * mask[b, g k, p] *
    input[b, c](p * stride - padding + k * dilation + offset[b, g k, p])``: the input read bilinearly in pixel
    coordinates (zero outside), ``g`` the offset group of channel ``c``.

    Args:
        input: ``[B, C, H, W]``, float16, bfloat16, float32 or float64.
        offset: ``[B, 2 * offset_groups * kh * kw, H_out, W_out]``: (dy, dx) of tap k of group g at channels
            ``2 (g kh kw + k)`` and ``2 (g kh kw + k) + 1``, k = i * kw + j.
        weight: ``[C_out, C / groups, kh, kw]``, in ``input``'s dtype.
        bias: optional ``[C_out]``, in ``input``'s dtype.
        stride: an int or an (h, w) pair, at least 1.
        padding: an int or an (h, w) pair of zero rows and columns around the input, at least 0.
        dilation: an int or an (h, w) pair, the spacing of the kernel's taps, at least 1.
        mask: optional ``[B, offset_groups * kh * kw, H_out, W_out]`` (DCNv2's modulation, e.g. a sigmoid).
        plan: a :class:`~stgs_kernels.deform_conv.DeformConvPlan` to run the call with; default:
            :func:`~stgs_kernels.deform_conv.plan_deform_conv`'s for the device.

    Returns ``[B, C_out, H_out, W_out]`` in ``input``'s dtype and memory format (channels last for a channels-last
    input, which is read in place; its gradient comes back laid out so too), differentiable with respect to input,
    offset, mask, weight and bias. Sums run in float32 (float64 for float64 input); float16 / bfloat16 input, weight and
    bias are read and written as they are, while offsets and mask, which place the taps, are used in float32
    (their gradients come back in their own dtype). Under ``torch.autocast`` input, weight and bias are cast to
    the autocast dtype. Locations are not clamped: a tap outside the image reads zero, a non-finite offset reads
    zero and gets a zero gradient.
    """
    device = input.device.type if isinstance(input, torch.Tensor) else None
    if device in ("cuda", "cpu") and torch.is_autocast_enabled(device) and isinstance(weight, torch.Tensor):
        # cast before the checks: under autocast the layer before hands over its half output beside float32 weights
        half = torch.get_autocast_dtype(device)
        if input.dtype != torch.float64 and input.is_floating_point():
            input, weight = input.to(half), weight.to(half)
            bias = bias.to(half) if isinstance(bias, torch.Tensor) else bias
    (sh, sw), (ph, pw), (dh, dw), G = _check(input, offset, weight, bias, mask, stride, padding, dilation)
    if plan is None:
        plan = plan_deform_conv(input.device.type)
    elif not isinstance(plan, DeformConvPlan):
        raise TypeError(f"plan must be a DeformConvPlan, got {type(plan).__name__}")
    dt = torch.float64 if input.dtype == torch.float64 else torch.float32
    x = input.contiguous(memory_format=ops.memory_format(input))  # a channels-last input read as it is
    offset = offset.to(dt).contiguous()
    mask_t = x.new_empty(0, 0, 0, 0, dtype=dt) if mask is None else mask.to(dt).contiguous()
    bias_t = weight.new_empty(0) if bias is None else bias.contiguous()
    if x.dtype not in HALF_DTYPES and x.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"input must be float16, bfloat16, float32 or float64, got {x.dtype}")
    return ops._deform_conv2d(x, offset, mask_t, weight.contiguous(), bias_t, [sh, sw, ph, pw, dh, dw, G],
                              list(plan.args()))


class DeformConv2d(nn.Module):
    """A deformable convolution layer whose ``forward(input, offset, mask=None)`` calls :func:`deform_conv2d`;
    parameters ``weight [C_out, C_in / groups, kh, kw]`` and ``bias [C_out]`` (if ``bias``) as
    ``torchvision.ops.DeformConv2d``'s, initialised alike, so that its state dicts load either way."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size, stride=1, padding=0, dilation=1,
                 groups: int = 1, bias: bool = True):
        super().__init__()
        kh, kw = _pair("kernel_size", kernel_size, 1)
        if in_channels <= 0 or out_channels <= 0 or groups <= 0 or in_channels % groups or out_channels % groups:
            raise ValueError(f"in_channels ({in_channels}) and out_channels ({out_channels}) must be positive "
                             f"multiples of groups ({groups})")
        self.stride, self.padding = _pair("stride", stride, 1), _pair("padding", padding, 0)
        self.dilation = _pair("dilation", dilation, 1)
        self.groups = groups
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels // groups, kh, kw))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.weight.shape[1] * self.weight.shape[2] * self.weight.shape[3]
            bound = 1 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, input: torch.Tensor, offset: torch.Tensor, mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """input ``[B, C_in, H, W]``, offset ``[B, 2 G kh kw, H_out, W_out]``, mask ``[B, G kh kw, H_out, W_out]``
        -> ``[B, C_out, H_out, W_out]``."""
        return deform_conv2d(input, offset, self.weight, self.bias, self.stride, self.padding, self.dilation, mask)

    def extra_repr(self) -> str:
        return (f"{self.weight.shape[1] * self.groups}, {self.weight.shape[0]}, kernel_size="
                f"{tuple(self.weight.shape[2:])}, stride={self.stride}, padding={self.padding}, "
                f"dilation={self.dilation}, groups={self.groups}, bias={self.bias is not None}")
