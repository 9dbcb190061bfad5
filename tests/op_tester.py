"""The tester every public op fills in (``tests/test_ops.py``): its function, its float64 pure-torch reference,
how to make fresh random inputs, and its bad-input cases. From those, each op gets the same tests: forward
against the reference, gradients against the reference's, float64 gradcheck on small sizes, CPU against CUDA,
and one test per bad input. (``test_opcheck.py`` runs ``torch.library.opcheck`` on every registered op.)"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import torch

from helpers import as_tuple, weighted_sum


@dataclass
class OpCase:
    """One public op under test.

    ``make(device, dtype, seed, small)`` returns ``(args, kwargs)`` of a call; the tensors among ``args`` (or in
    lists among them) that require grad are the inputs gradients are checked for. ``op`` and ``reference`` take
    the same arguments; the reference computes in whatever dtype it is given (it gets float64 CPU copies).
    ``bad`` maps a case name to ``(edit, error type, word the message must hold)``, ``edit(args, kwargs)``
    returning the bad call's ``(args, kwargs)``."""

    name: str
    make: Callable
    op: Callable
    reference: Callable
    rtol: float = 1e-4
    atol: float = 1e-5
    grad_rtol: float = 1e-3
    grad_atol: float = 1e-4
    gradcheck: bool = True
    # gradcheck's tolerance between two backward runs of the same inputs: 0 unless the backward adds with float
    # atomics on CUDA, whose order changes the last bits
    nondet_tol: float = 0.0
    bad: dict = field(default_factory=dict)
    # positions in ``args`` of the tensors (or lists of them) a user may pass in float16 / bfloat16: the payload
    # the op sums, whose dtype its outputs take (geometry stays float32)
    half: tuple = ()
    # where an op stores an intermediate in half too (the deformable convolution's columns, read by half
    # products), the outputs' extra absolute tolerance, in roundings u of their largest magnitude
    half_intermediate: float = 0.0

    def __repr__(self) -> str:
        return self.name


def _map_tensors(args, fn):
    out = []
    for a in args:
        if isinstance(a, torch.Tensor):
            out.append(fn(a))
        elif isinstance(a, list) and a and all(isinstance(t, torch.Tensor) for t in a):
            out.append([fn(t) for t in a])
        else:
            out.append(a)
    return out


def leaves(args) -> list:
    """The tensors of ``args`` (lists included) that require grad, in order."""
    found = []
    _map_tensors(args, lambda t: found.append(t) if t.requires_grad else None)
    return found


def moved(args, device=None, dtype=None) -> list:
    """Fresh leaves: every tensor of ``args`` on ``device`` and, if floating point, in ``dtype``, requiring grad
    where the original does."""
    def move(t):
        kw = {"device": device} if device is not None else {}
        if dtype is not None and t.is_floating_point():
            kw["dtype"] = dtype
        return t.detach().to(**kw).requires_grad_(t.requires_grad)
    return _map_tensors(args, move)


LAYOUTS = ("strided", "offset", "padded_rows")


def relaid(args, layout: str) -> list:
    """Fresh leaves holding the same values as the tensors of ``args`` in another memory layout, requiring grad
    where the original does: ``strided`` (tensors of rank >= 2 stored with their last two dimensions swapped, so
    their last dimension is strided), ``offset`` (each a view one element into a larger buffer: its data pointer
    is not 16-byte aligned) or ``padded_rows`` (rows of one element more than the last dimension: that
    dimension stays contiguous, as the GPU's 4-vector reads want, while its rows start at every alignment)."""
    def relay(t):
        grad, t = t.requires_grad, t.detach()
        if layout == "strided" and t.dim() >= 2:
            out = t.transpose(-1, -2).contiguous().transpose(-1, -2)
        elif layout == "offset":
            buf = t.new_empty(t.numel() + 1)
            out = buf[1:].view(t.shape)
            out.copy_(t)
        elif layout == "padded_rows" and t.dim() >= 1 and t.shape[-1] > 0:
            buf = t.new_empty(*t.shape[:-1], t.shape[-1] + 1)
            out = buf[..., 1:]
            out.copy_(t)
        else:
            out = t.clone()
        return out.requires_grad_(grad)
    return _map_tensors(args, relay)


def halved(args, positions, dtype) -> list:
    """``args`` with the tensors at ``positions`` (lists included) as fresh leaves in ``dtype``."""
    def cast(t):
        return t.detach().to(dtype).requires_grad_(t.requires_grad)
    return [(_map_tensors([a], cast)[0] if i in positions else a) for i, a in enumerate(args)]


def float_outputs(out) -> tuple:
    return tuple(o for o in as_tuple(out) if o.is_floating_point())


def gradients(fn, args, kwargs, seed=0):
    """Outputs of ``fn(*args, **kwargs)`` and the gradients of a random weighted sum of them with respect to
    the leaves of ``args`` (zeros where an input does not reach the outputs)."""
    outs = float_outputs(fn(*args, **kwargs))
    wrt = leaves(args)
    grads = torch.autograd.grad(weighted_sum(outs, seed), wrt, allow_unused=True)
    return outs, [torch.zeros_like(w) if g is None else g for w, g in zip(wrt, grads)]


def with_leaves(args, values) -> list:
    """``args`` with its leaves replaced, in order, by ``values`` (for gradcheck's function of tensors)."""
    it = iter(values)
    return _map_tensors(args, lambda t: next(it) if t.requires_grad else t)
