"""Gaussian frame offsets ``R(q) (s * p)`` (:func:`frame_offsets`): the public function with its checks, and its
registered ops ``stgs::frame_offsets`` / ``stgs::frame_offsets_backward`` (Warp kernels in ``kernels.py``)."""

from __future__ import annotations

import torch

from .. import _warp
from .._checks import as_dtype, check_float
from .._dispatch import registered_op
from . import kernels


def frame_offsets(local: torch.Tensor, scales: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """Points of each Gaussian's own frame, scaled and rotated into the frame its mean lives in: ``R(q) (s * p)``.

    Args:
        local: ``[..., M, 3]``, M points ``p`` per Gaussian.
        scales: ``[..., 3]``, the Gaussians' scales ``s`` (the same leading dimensions ``...``).
        rotations: ``[..., 4]``, quaternions ``(w, x, y, z)``, normalised here as
            :func:`~stgs_kernels.quaternion_to_matrix` normalises them (one of norm below 1e-12 counts as the
            identity and gets no gradient).

    Returns ``[..., M, 3]`` in the inputs' promoted dtype (as the torch expression ``R @ (s * p)`` would give),
    computed in float32 (float64 where that is the dtype), one kernel a call; differentiable with respect to all
    three inputs (gradients in each input's dtype). The offsets of GISA's reference points (the paper's GGA).
    """
    for name, t in (("local", local), ("scales", scales), ("rotations", rotations)):
        check_float(name, t)
    if local.dim() < 2 or local.shape[-1] != 3:
        raise ValueError(f"local must have shape [..., M, 3], got {tuple(local.shape)}")
    lead = tuple(local.shape[:-2])
    if tuple(scales.shape) != lead + (3,):
        raise ValueError(f"scales must have shape [..., 3] = {list(lead + (3,))} (local's leading dimensions), got "
                         f"{list(scales.shape)}")
    if tuple(rotations.shape) != lead + (4,):
        raise ValueError(f"rotations must have shape [..., 4] = {list(lead + (4,))} (local's leading dimensions), "
                         f"got {list(rotations.shape)}")
    for name, t in (("scales", scales), ("rotations", rotations)):
        if t.device != local.device:
            raise ValueError(f"{name} is on {t.device} but local is on {local.device}")
    out_dtype = torch.promote_types(torch.promote_types(local.dtype, scales.dtype), rotations.dtype)
    dt = torch.float64 if out_dtype == torch.float64 else torch.float32
    M = local.shape[-2]
    if local.numel() * 4 >= 2 ** 31:
        raise ValueError("frame_offsets takes fewer than 2^29 points a call; split the batch")
    out = _frame_offsets(as_dtype(local, dt).reshape(-1, 3), as_dtype(scales, dt).reshape(-1, 3),
                         as_dtype(rotations, dt).reshape(-1, 4), M)
    return as_dtype(out.reshape(local.shape), out_dtype)


@registered_op("stgs::frame_offsets")
def _frame_offsets(local: torch.Tensor, scales: torch.Tensor, rotations: torch.Tensor,
                   points_per_gaussian: int) -> torch.Tensor:
    """local [G * M, 3], scales [G, 3], rotations [G, 4] (one dtype) -> [G * M, 3]."""
    local, scales, rotations = (t.contiguous() for t in (local, scales, rotations))
    out = torch.empty_like(local)
    _warp.launch(_warp.concrete_kernel(kernels.frame_offsets_kernel, local.dtype), local.shape[0],
                 [local, scales, rotations, int(points_per_gaussian), 0, out], like=local,
                 split="first")  # each point stored by its thread: on the CPU, on every core
    return out


@_frame_offsets.register_fake
def _(local, scales, rotations, points_per_gaussian):
    return torch.empty_like(local, memory_format=torch.contiguous_format)


@registered_op("stgs::frame_offsets_backward")
def _frame_offsets_backward(grad_out: torch.Tensor, local: torch.Tensor, scales: torch.Tensor,
                            rotations: torch.Tensor, points_per_gaussian: int,
                            need_local: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gradients of (local, scales, rotations) of ``stgs::frame_offsets`` (local's empty without ``need_local``)."""
    grad_out, local, scales, rotations = (t.contiguous() for t in (grad_out, local, scales, rotations))
    grad_local = torch.empty_like(local) if need_local else local.new_empty(0, 3)
    grad_scales = torch.empty_like(scales)
    grad_rotations = torch.empty_like(rotations)
    _warp.launch(_warp.concrete_kernel(kernels.frame_offsets_backward_kernel, local.dtype), scales.shape[0],
                 [local, scales, rotations, grad_out, int(points_per_gaussian), int(need_local), 0, grad_local,
                  grad_scales, grad_rotations], like=local,
                 split="first")  # each Gaussian's gradients stored by its thread
    return grad_local, grad_scales, grad_rotations


@_frame_offsets_backward.register_fake
def _(grad_out, local, scales, rotations, points_per_gaussian, need_local):
    fresh = dict(memory_format=torch.contiguous_format)
    return (torch.empty_like(local, **fresh) if need_local else local.new_empty(0, 3),
            torch.empty_like(scales, **fresh), torch.empty_like(rotations, **fresh))


def _setup(ctx, inputs, output):
    local, scales, rotations, points_per_gaussian = inputs
    ctx.save_for_backward(local, scales, rotations)
    ctx.points_per_gaussian = points_per_gaussian


def _grad(ctx, grad_out):
    local, scales, rotations = ctx.saved_tensors
    need = ctx.needs_input_grad
    grad_local, grad_scales, grad_rotations = _frame_offsets_backward(
        grad_out, local, scales, rotations, ctx.points_per_gaussian, bool(need[0]))
    return (grad_local if need[0] else None, grad_scales if need[1] else None,
            grad_rotations if need[2] else None, None)


_frame_offsets.register_autograd(_grad, setup_context=_setup)
