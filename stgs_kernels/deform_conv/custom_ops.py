"""The registered torch ops of the modulated deformable convolution (``stgs::deform_conv2d`` and
``stgs::deform_conv2d_backward``) with their fake tensors and autograd.

Each takes the output pixels in chunks (:func:`.plan.chunks`): the Warp kernels write a chunk's bilinear columns
into one reused buffer and torch's matmul forms the products with the weight, so that no column buffer of the
whole batch is ever made. The backward recomputes a chunk's columns for the weight's gradient instead of keeping
them. Two layouts (``DeformConvPlan.channels_last``): channels first, as the input (``kernels.py``: columns
``[images, C k^2, pixels]``, each tap adding into the input's gradient), or channels last (``channels_last_kernels.py``,
``geometry_kernels.py`` and ``tap_grad_kernels.py``: the input read channels last, a copy unless it is laid out so,
columns ``[images, pixels, C k^2]``, the input's gradient gathered per input pixel or added by each tap's 4-channel
atomics). Inputs arrive checked, contiguous (``x`` contiguous or channels last: the output and its gradient then
laid out as ``x``) and in their compute dtypes from the public
function (``op.py``): ``x`` and ``weight`` in one dtype (float16 / bfloat16 allowed), offsets and mask in the
compute dtype (float32 for half ``x``), empty ``mask`` / ``bias`` tensors for none.
"""

from __future__ import annotations

import functools
from typing import Sequence

import torch

from .. import _warp
from .._dispatch import registered_op
from . import channels_last_kernels, geometry_kernels, kernels, tap_grad_kernels
from .plan import DeformConvPlan, chunks


def memory_format(x: torch.Tensor) -> torch.memory_format:
    """``torch.channels_last`` for a 4-D tensor laid out so (and not also contiguous), else contiguous: the layout
    the ops keep for the output and the input's gradient."""
    if x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def _kernel(kernel, x: torch.Tensor):
    return _warp.concrete_kernel(kernel, _compute_dtype(x), x.dtype if x.dtype in _warp.HALF_DTYPES else None)


@functools.lru_cache(maxsize=1024)
def _taps(geometry: tuple, kh: int, kw: int, group_channels: int, slice_channels: int, out_w: int, b0: int, p0: int,
          n: int):
    """The kernels' ``Taps`` of one chunk (made once per distinct set of ints: the kernels only read it)."""
    t = kernels.Taps()
    (t.stride_h, t.stride_w, t.pad_h, t.pad_w, t.dil_h, t.dil_w, t.offset_groups) = (int(v) for v in geometry)
    t.kh, t.kw, t.group_channels, t.out_w, t.b0, t.p0, t.n = kh, kw, group_channels, out_w, b0, p0, n
    t.slice_channels = slice_channels
    t.slices = -(-group_channels // slice_channels)
    return t


class _Shape:
    """The sizes of a call, from its tensors, and which of the plan's ways apply to them (every choice the op's
    paths read)."""

    def __init__(self, x, offset, weight, geometry, plan: DeformConvPlan):
        self.B, self.C, self.H, self.W = x.shape
        self.Cout, cg_in, self.kh, self.kw = weight.shape
        self.groups = self.C // cg_in
        self.K = self.kh * self.kw
        self.Ho, self.Wo = offset.shape[-2:]
        self.P = self.Ho * self.Wo
        self.geometry = tuple(int(v) for v in geometry)
        self.G = self.geometry[6]
        self.rows = self.C * self.K  # column rows
        self.group_rows = cg_in * self.K  # column rows of one convolution group
        group_channels = self.C // self.G
        self.slice_channels = min(plan.tap_channels or group_channels, max(1, group_channels))
        self.slices = -(-group_channels // self.slice_channels)  # threads per tap
        self.Cg, self.Mg = cg_in, self.Cout // self.groups  # input and output channels of a convolution group
        # the channels-last path indexes the taps' corners with int32
        self.channels_last = plan.channels_last and 4 * self.B * self.G * self.K * self.P < 2 ** 31
        # channels last: the input's gradient by each tap's vector atomics (its runs of 4 channels contiguous)
        runs = cg_in % 4 == 0 and group_channels % 4 == 0  # every group's channels in runs of 4
        self.tap_atomics = self.channels_last and plan.input_grad_atomics and runs
        self.column_runs = plan.column_runs and runs
        # the products as 1 x 1 convolutions (channels first): as planned, or for TF32 float32 products on CUDA
        self.conv_products = plan.conv_products or (
            plan.tf32_convolution and x.is_cuda and x.dtype == torch.float32 and torch.backends.cudnn.allow_tf32)
        elements = min(2 ** 31 - 1, max(1, plan.chunk_bytes // x.element_size()))
        self.chunks = tuple(chunks(self.B, self.P, self.rows, elements))  # (b0, nb, p0, n) each

    def buffer(self, like: torch.Tensor) -> torch.Tensor:
        """The column buffer of the largest chunk."""
        b0, nb, p0, n = self.chunks[0]
        return like.new_empty(nb * self.rows * n)

    def weight_groups(self, weight: torch.Tensor) -> torch.Tensor:
        """``weight`` as ``[groups, Cout / groups, C / groups * k^2]``, each row's columns ordered (channel, k):
        the channels-first columns' rows. Channels last: ordered (k, channel), a copy."""
        if self.channels_last:
            return weight.reshape(self.groups, self.Mg, self.Cg, self.K).transpose(2, 3).reshape(
                self.groups, self.Mg, self.group_rows)
        return weight.reshape(self.groups, self.Mg, self.group_rows)

    def weight_of_groups(self, grad: torch.Tensor) -> torch.Tensor:
        """The weight's layout ``[Cout, C / groups, kh, kw]`` (contiguous, as the op's fake says) of a gradient laid
        out as :meth:`weight_groups`."""
        if self.channels_last:
            grad = grad.view(self.groups, self.Mg, self.K, self.Cg).transpose(2, 3)
        return grad.reshape(self.Cout, self.Cg, self.kh, self.kw).contiguous()

    def taps(self, b0, p0, n):
        return _taps(self.geometry, self.kh, self.kw, self.C // self.G, self.slice_channels, self.Wo, b0, p0, n)


def _group_columns(cols: torch.Tensor, s: _Shape, gr: int) -> torch.Tensor:
    """Convolution group ``gr``'s channels-last columns ``[nb, n, C / groups * k^2]`` (a view)."""
    return cols[:, :, gr * s.group_rows:(gr + 1) * s.group_rows]


def _columns_last(xl, offset, mask, s: _Shape, buf, b0, nb, p0, n) -> torch.Tensor:
    """The chunk's channels-last columns ``[nb, n, C k^2]`` in ``buf``, from the channels-last input ``xl``."""
    cols = buf[:nb * s.rows * n].view(nb, n, s.rows)
    _warp.launch(_kernel(channels_last_kernels.channels_last_columns_kernel, xl), nb * n * s.K * s.G * s.slices,
                 [xl, offset, mask, s.taps(b0, p0, n), s.Cg, int(s.column_runs), 0, cols], like=xl, split="first")
    return cols


def _columns(x, offset, mask, s: _Shape, buf, b0, nb, p0, n) -> torch.Tensor:
    """The chunk's channels-first columns ``[nb, groups, C / groups * k^2, n]`` in ``buf``."""
    cols = buf[:nb * s.rows * n].view(nb, s.rows, n)
    _warp.launch(_kernel(kernels.columns_kernel, x), nb * s.G * s.slices * s.K * n,
                 [x, offset, mask, s.taps(b0, p0, n), 0, cols], like=x,
                 split="first")  # each column element stored by its tap's thread: on the CPU, on every core
    return cols.view(nb, s.groups, s.group_rows, n)


@registered_op("stgs::deform_conv2d")
def _deform_conv2d(x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor,
                   bias: torch.Tensor, geometry: Sequence[int], plan: Sequence[int]) -> torch.Tensor:
    """x [B, C, H, W], offset [B, 2 G k^2, Ho, Wo], mask [B, G k^2, Ho, Wo] or empty, weight [Cout, C / groups,
    kh, kw], bias [Cout] or empty -> [B, Cout, Ho, Wo]; ``geometry`` = (stride_h, stride_w, pad_h, pad_w, dil_h,
    dil_w, G); ``plan``: the :class:`~.plan.DeformConvPlan` as its ``args()``."""
    plan = DeformConvPlan.from_args(plan)
    s = _Shape(x, offset, weight, geometry, plan)
    out = _output(x, offset, weight)
    if out.numel() == 0:
        return out
    out3 = out.view(s.B, s.Cout, s.P)
    with torch.autocast(x.device.type, enabled=False):
        (_forward_last if s.channels_last else _forward_first)(x, offset, mask, weight, s, out3)
        if bias.numel() > 0:
            out += bias.view(1, s.Cout, 1, 1)
    return out


def _forward_first(x, offset, mask, weight, s: _Shape, out3) -> None:
    """The forward's products, channels first: ``out3 [B, Cout, P]`` written chunk by chunk."""
    buf = s.buffer(x)
    w = s.weight_groups(weight)
    for b0, nb, p0, n in s.chunks:
        cols = _columns(x, offset, mask, s, buf, b0, nb, p0, n)
        if s.conv_products:
            out3[b0:b0 + nb, :, p0:p0 + n] = torch.nn.functional.conv1d(
                cols.view(nb, s.rows, n), weight.view(s.Cout, s.group_rows, 1), groups=s.groups)
        elif n == s.P and out3.is_contiguous():
            torch.matmul(w, cols, out=out3[b0:b0 + nb].view(nb, s.groups, s.Mg, n))
        else:
            out3[b0:b0 + nb, :, p0:p0 + n] = torch.matmul(w, cols).view(nb, s.Cout, n)


def _forward_last(x, offset, mask, weight, s: _Shape, out3) -> None:
    """The forward's products, channels last: ``out3 [B, Cout, P]`` written chunk by chunk."""
    buf = s.buffer(x)
    w = s.weight_groups(weight)
    xl = x.permute(0, 2, 3, 1).contiguous()
    for b0, nb, p0, n in s.chunks:
        cols = _columns_last(xl, offset, mask, s, buf, b0, nb, p0, n)
        if s.groups == 1 and n == s.P:
            if out3.is_contiguous():
                torch.matmul(w[0], cols.transpose(1, 2), out=out3[b0:b0 + nb])
            else:  # a channels-last output: [B, P, Cout] contiguous
                torch.matmul(cols, w[0].t(), out=out3[b0:b0 + nb].transpose(1, 2))
            continue
        for gr in range(s.groups):
            out3[b0:b0 + nb, gr * s.Mg:(gr + 1) * s.Mg, p0:p0 + n] = torch.matmul(
                w[gr], _group_columns(cols, s, gr).transpose(1, 2))


def _output(x, offset, weight) -> torch.Tensor:
    """The forward's output ``[B, Cout, Ho, Wo]``, laid out as ``x`` (channels last or contiguous)."""
    return torch.empty((x.shape[0], weight.shape[0], offset.shape[-2], offset.shape[-1]), dtype=x.dtype,
                       device=x.device, memory_format=memory_format(x))


@_deform_conv2d.register_fake
def _(x, offset, mask, weight, bias, geometry, plan):
    return _output(x, offset, weight)


def _empty4(t: torch.Tensor) -> torch.Tensor:
    """The empty stand-in of an absent 4-D tensor (a mask, a gradient not asked for)."""
    return t.new_empty(0, 0, 0, 0)


def _has_mask(mask: torch.Tensor) -> bool:
    return mask.shape[1] > 0  # a mask of an empty batch has its channels


def _input_grad_entries(offset: torch.Tensor, mask: torch.Tensor, s: _Shape):
    """The taps' corners sorted by the input pixel they read: (starts [B G H W + 1], entry output pixels [E], entry
    kernel positions [E], entry weights [E]) of ``channels_last_kernels.sorted_entries_kernel``, E = 4 B G k^2
    H_out W_out."""
    taps = s.B * s.G * s.K * s.P
    dt = offset.dtype
    keys = torch.empty(4 * taps, dtype=torch.int32, device=offset.device)
    weights = torch.empty(4 * taps, dtype=dt, device=offset.device)
    _warp.launch(_warp.concrete_kernel(channels_last_kernels.corner_entries_kernel, dt), taps,
                 [offset, mask, s.taps(0, 0, s.P), s.H, s.W, 0, keys, weights], like=offset, split="first")
    keys, order = torch.sort(keys, stable=True)  # within a pixel, its taps in entry order
    starts = torch.empty(s.B * s.G * s.H * s.W + 1, dtype=torch.int32, device=offset.device)
    entry_pixels = torch.empty_like(keys)
    entry_positions = torch.empty_like(keys)
    entry_weights = torch.empty_like(weights)
    _warp.launch(_warp.concrete_kernel(channels_last_kernels.sorted_entries_kernel, dt), 4 * taps + 1,
                 [keys, order, weights, 0, s.taps(0, 0, s.P), starts, entry_pixels, entry_positions, entry_weights],
                 like=offset, split="first")
    return starts, entry_pixels, entry_positions, entry_weights


@registered_op("stgs::deform_conv2d_backward")
def _deform_conv2d_backward(grad_out: torch.Tensor, x: torch.Tensor, offset: torch.Tensor, mask: torch.Tensor,
                            weight: torch.Tensor, geometry: Sequence[int], plan: Sequence[int],
                            need: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                                                          torch.Tensor]:
    """Gradients of (x, offset, mask, weight, bias) of ``stgs::deform_conv2d``; ``need`` = which of (x, offset and
    mask, weight, bias) to compute (the others are empty). Summed in the compute dtype, returned in each input's
    dtype."""
    plan = DeformConvPlan.from_args(plan)
    need_x, need_geometry, need_weight, need_bias = (bool(v) for v in need)
    s = _Shape(x, offset, weight, geometry, plan)
    dt = _compute_dtype(x)
    # stored by each tap's thread (channels last: by its block), or added by each of its slices
    new = torch.empty_like if s.slices == 1 or s.channels_last else torch.zeros_like
    grad_offset = new(offset) if need_geometry else _empty4(offset)
    grad_mask = new(mask) if need_geometry and _has_mask(mask) else _empty4(mask)
    grad_x = _empty4(x)
    grad_weight = _empty4(weight)
    grad_bias = weight.new_empty(0)
    go3 = grad_out.reshape(s.B, s.Cout, s.P)
    with torch.autocast(x.device.type, enabled=False):
        if need_bias:
            grad_bias = go3.sum((0, 2), dtype=dt).to(weight.dtype)
        if grad_out.numel() > 0 and (need_x or need_geometry or need_weight):
            grad_x, grad_weight = (_backward_last if s.channels_last else _backward_first)(
                go3, x, offset, mask, weight, s, (need_x, need_geometry, need_weight), grad_offset, grad_mask)
        else:
            grad_x = torch.zeros_like(x) if need_x else grad_x
            grad_weight = torch.zeros_like(weight) if need_weight else grad_weight
            grad_offset.zero_()
            grad_mask.zero_()
    return grad_x.to(x.dtype, memory_format=memory_format(x)), grad_offset, grad_mask, grad_weight.to(weight.dtype), \
        grad_bias


def _add_products(acc: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> None:
    """``acc += (a @ b).sum(0)`` in ``acc``'s dtype (``a``, ``b`` batched over their first dimension, images):
    one fused multiply-add for a single image in ``acc``'s dtype."""
    if a.shape[0] == 1 and a.dtype == acc.dtype:
        (acc.addmm_ if acc.dim() == 2 else acc.baddbmm_)(a[0], b[0])
    elif a.shape[0] == 1:
        acc += torch.matmul(a[0], b[0])
    else:
        acc += torch.matmul(a, b).sum(0, dtype=acc.dtype)


def _backward_first(go3, x, offset, mask, weight, s: _Shape, need, grad_offset, grad_mask):
    """The channels-first backward: (dL/dx, dL/dweight) in the compute dtype (empty where not needed), the
    offsets' and mask's gradients written into ``grad_offset`` / ``grad_mask`` (with ``need[1]``)."""
    need_x, need_geometry, need_weight = need
    dt = _compute_dtype(x)
    grad_x = torch.zeros_like(x, dtype=dt, memory_format=memory_format(x)) if need_x else _empty4(x)
    grad_weight = torch.zeros(weight.shape, dtype=dt, device=x.device) if need_weight else _empty4(weight)
    w = s.weight_groups(weight)
    gw = grad_weight.view(s.groups, s.Mg, s.group_rows) if need_weight else None
    # the columns' buffer: filled for the weight's gradient, else only its shape is read (by the convolution)
    buf = s.buffer(x) if need_weight or s.conv_products else None
    grad_buf = s.buffer(x) if (need_x or need_geometry) and not s.conv_products else None
    kernel = _kernel(kernels.columns_backward_kernel, x)
    for b0, nb, p0, n in s.chunks:
        go = go3[b0:b0 + nb, :, p0:p0 + n].reshape(nb, s.groups, s.Mg, n)
        cols = _columns(x, offset, mask, s, buf, b0, nb, p0, n) if need_weight else \
            None if buf is None else buf[:nb * s.rows * n].view(nb, s.groups, s.group_rows, n)
        grad_cols = None
        if s.conv_products:
            # one 1 x 1 convolution's backward: the columns' and the weight's gradients
            grad_cols, g, _ = torch.ops.aten.convolution_backward(
                go.view(nb, s.Cout, n), cols.view(nb, s.rows, n), weight.view(s.Cout, s.group_rows, 1),
                None, [1], [0], [1], False, [0], s.groups, [need_x or need_geometry, need_weight, False])
            if need_weight:
                gw += g.view_as(gw).to(dt)
        else:
            if need_weight:
                _add_products(gw, go, cols.transpose(-1, -2))
            if need_x or need_geometry:
                grad_cols = grad_buf[:nb * s.rows * n].view(nb, s.groups, s.group_rows, n)
                torch.matmul(w.transpose(-1, -2), go, out=grad_cols)
        if grad_cols is not None:
            grad_cols = grad_cols.reshape(nb, s.rows, n)
            _warp.launch(kernel, nb * s.G * s.slices * s.K * n,
                         [x, offset, mask, grad_cols, s.taps(b0, p0, n), int(need_x), int(need_geometry), 0, grad_x,
                          grad_offset, grad_mask], like=x,
                         # the CPU's taps on every core; taps of several ranges add into the same pixels (and, with
                         # slices, into the same taps' gradients)
                         split="first", summed=(("grad_x",) if need_x else ()) + (
                             ("grad_offset", "grad_mask") if need_geometry and s.slices > 1 else ()))
    return grad_x, grad_weight


def _backward_last(go3, x, offset, mask, weight, s: _Shape, need, grad_offset, grad_mask):
    """The channels-last backward: as :func:`_backward_first`; the input's gradient gathered per input pixel
    (channels last, then laid out as the input)."""
    need_x, need_geometry, need_weight = need
    dt = _compute_dtype(x)
    xl = x.permute(0, 2, 3, 1).contiguous()
    w = s.weight_groups(weight)
    grad_xl = x.new_zeros(s.B, s.H, s.W, s.C, dtype=dt) if need_x else None
    entries = _input_grad_entries(offset, mask, s) if need_x and not s.tap_atomics else None
    gw = torch.zeros(s.groups, s.Mg, s.group_rows, dtype=dt, device=x.device) if need_weight else None
    buf = s.buffer(x) if need_weight else None
    grad_buf = s.buffer(x) if need_x or need_geometry else None
    for b0, nb, p0, n in s.chunks:
        go = go3[b0:b0 + nb, :, p0:p0 + n]
        cols = _columns_last(xl, offset, mask, s, buf, b0, nb, p0, n) if need_weight else None
        grad_cols = None if grad_buf is None else grad_buf[:nb * s.rows * n].view(nb, n, s.rows)
        for gr in range(s.groups):
            go_g = go[:, gr * s.Mg:(gr + 1) * s.Mg]  # [nb, Mg, n]
            if need_weight:
                _add_products(gw[gr], go_g, _group_columns(cols, s, gr))
            if grad_cols is None:
                continue
            if s.groups == 1:
                torch.matmul(go_g.transpose(1, 2), w[0], out=grad_cols)
            else:
                _group_columns(grad_cols, s, gr).copy_(torch.matmul(go_g.transpose(1, 2), w[gr]))
        taps = s.taps(b0, p0, n)
        if s.tap_atomics:
            _warp.launch(_kernel(tap_grad_kernels.tap_grads_kernel, x), nb * n * s.G * s.K,
                         [xl, offset, mask, grad_cols, taps, s.Cg, int(need_x), int(need_geometry), 0,
                          grad_xl if need_x else _empty4(grad_offset), grad_offset, grad_mask], like=x,
                         block_dim=tap_grad_kernels.LAUNCH_BLOCK_DIM)
            continue
        if need_geometry:
            _warp.launch(_kernel(geometry_kernels.geometry_grad_kernel, x), nb * n * s.G * s.K,
                         [xl, offset, mask, grad_cols, taps, s.Cg, 0, grad_offset, grad_mask], like=x,
                         block_dim=geometry_kernels.LAUNCH_BLOCK_DIM)
        if need_x:
            # each thread adds into its own element: on the CPU, on every core
            _warp.launch(_kernel(channels_last_kernels.gathered_input_grad_kernel, x), nb * s.H * s.W * s.G * s.slices,
                         [grad_cols, *entries, taps, s.Cg, 0, grad_xl], like=x, split="first")
    # laid out as the input and in its dtype in one pass
    grad_x = grad_xl.permute(0, 3, 1, 2).to(x.dtype, memory_format=memory_format(x)) if need_x else _empty4(x)
    return grad_x, s.weight_of_groups(gw) if need_weight else _empty4(weight)


@_deform_conv2d_backward.register_fake
def _(grad_out, x, offset, mask, weight, geometry, plan, need):
    need_x, need_geometry, need_weight, need_bias = (bool(v) for v in need)
    return (torch.empty_like(x) if need_x else _empty4(x),
            torch.empty_like(offset) if need_geometry else _empty4(offset),
            torch.empty_like(mask) if need_geometry and _has_mask(mask) else _empty4(mask),
            torch.empty_like(weight) if need_weight else _empty4(weight),
            weight.new_empty(weight.shape[0] if need_bias else 0))


def _setup(ctx, inputs, output):
    x, offset, mask, weight, bias, geometry, plan = inputs
    ctx.save_for_backward(x, offset, mask, weight)
    ctx.args = (geometry, plan)
    ctx.has_mask = _has_mask(mask)


def _grad(ctx, grad_out):
    x, offset, mask, weight = ctx.saved_tensors
    need = ctx.needs_input_grad
    need_geometry = bool(need[1] or need[2])
    gx, goffset, gmask, gw, gb = _deform_conv2d_backward(
        grad_out, x, offset, mask, weight, *ctx.args, [int(need[0]), int(need_geometry), int(need[3]), int(need[4])])
    return (gx if need[0] else None,
            goffset if need[1] else None,
            gmask if need[2] and ctx.has_mask else None,
            gw if need[3] else None,
            gb if need[4] else None,
            None,  # geometry
            None)  # plan


_deform_conv2d.register_autograd(_grad, setup_context=_setup)
