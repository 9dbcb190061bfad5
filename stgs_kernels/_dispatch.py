"""Registered torch ops whose eager calls skip torch's dispatcher.

``registered_op(name)`` registers a function as a ``torch.library.custom_op`` (schema, fake tensor, autograd: what
``torch.compile``, ``torch.export``, ``opcheck`` and dispatch modes see) and returns a callable that, in plain eager
code, calls the function itself, or for gradients an ``autograd.Function`` built from the same setup and
backward: the dispatcher's Python layers (the op's autograd kernel, its redispatch and its backend wrapper) cost
several times a small kernel launch per call. Every other call (compiling, tracing, under a dispatch mode, a
torch function mode or a functorch transform, tensor subclasses such as fake tensors, fx proxies, a tensor list
whose tensors need gradients) goes through the registered op, unchanged.
"""

from __future__ import annotations

import collections.abc
import inspect
import typing
from typing import Optional

import torch

_PLAIN = (torch.Tensor, torch.nn.Parameter)


def _eager(args, tensors: Optional[tuple] = None, lists: Optional[tuple] = None) -> bool:
    """True when a call with ``args`` may skip the dispatcher: plain tensors, no mode or transform active.
    ``tensors`` and ``lists``: the positions of the arguments the op declares as tensors and as tensor lists
    (:func:`_tensor_positions`), the only ones looked at; None: every argument is."""
    if (torch.compiler.is_compiling() or torch.jit.is_tracing() or torch._C._len_torch_dispatch_stack() > 0
            or torch._C._are_functorch_transforms_active() or torch._C._has_torch_function(args)):
        return False  # the last: a torch function mode, or an argument with __torch_function__ (fx proxies)
    if tensors is None:
        tensors = tuple(i for i, a in enumerate(args) if isinstance(a, torch.Tensor))
        lists = tuple(i for i, a in enumerate(args) if isinstance(a, (list, tuple)))
    n = len(args)
    for i in tensors:
        a = args[i] if i < n else None
        if a is not None and (type(a) not in _PLAIN or a.is_meta):
            return False  # a subclass, or a meta tensor (the op's fake implementation sizes the outputs)
    for i in lists:
        if i < n:
            for t in args[i]:
                if isinstance(t, torch.Tensor) and (type(t) not in _PLAIN or t.requires_grad or t.is_meta):
                    return False  # the Function below does not track tensors inside lists; meta: as above
    return True


_TENSOR_HINTS = (torch.Tensor, Optional[torch.Tensor])
_LIST_HINTS = (list[torch.Tensor], typing.List[torch.Tensor], typing.Sequence[torch.Tensor])
_SEQUENCES = (list, tuple, collections.abc.Sequence)


def _tensor_positions(fn) -> tuple[Optional[tuple], Optional[tuple], Optional[tuple]]:
    """The positions of ``fn``'s parameters annotated as a tensor (or None), as a list of tensors, and as any
    list or sequence, from the annotations the custom op's schema is inferred from (``torch.library``); ``(None,
    None, None)`` where they cannot be read, and every argument is then looked at."""
    try:
        hints = typing.get_type_hints(fn)
        names = list(inspect.signature(fn).parameters)
    except Exception:  # noqa: BLE001 (any failure to read them only costs speed)
        return None, None, None
    tensors = tuple(i for i, name in enumerate(names) if hints.get(name) in _TENSOR_HINTS)
    lists = tuple(i for i, name in enumerate(names) if hints.get(name) in _LIST_HINTS)
    sequences = tuple(i for i, name in enumerate(names)
                      if (typing.get_origin(hints.get(name)) or hints.get(name)) in _SEQUENCES)
    return tensors, lists, sequences


class RegisteredOp:
    """A custom op (``.op``, a ``torch.library.CustomOpDef``) callable like it, eager calls taken directly. Only
    for ops that write none of their inputs (a direct call would not bump a written input's version counter)."""

    def __init__(self, name: str, fn):
        self.op = torch.library.custom_op(name, fn, mutates_args=())
        self._name = self.op._name
        self._fn = fn
        self._tensors, self._lists, self._sequences = _tensor_positions(fn)
        self._function = None
        self.__doc__ = fn.__doc__
        self.__wrapped__ = fn

    def register_fake(self, fake):
        return self.op.register_fake(fake)

    def register_autograd(self, backward, *, setup_context) -> None:
        self.op.register_autograd(backward, setup_context=setup_context)
        fn = self._fn

        # forward takes ctx and runs the op's setup itself: a Function with a separate setup_context has its
        # arguments bound to forward's signature (inspect.signature) on every apply
        def forward(ctx, *args):
            output = fn(*args)
            setup_context(ctx, args, output)
            return output

        # the inputs whose gradient may come as a list (every input where the annotations could not be read)
        sequences = None if self._sequences is None else frozenset(self._sequences)

        def grads(ctx, *grad_outputs):
            out = backward(ctx, *grad_outputs)
            # a list input's gradients (a tensor list's all None, see _eager; an int list's an empty list) are one
            # None for the Function; only list inputs get them
            return tuple(None if isinstance(g, list) and (sequences is None or i in sequences) else g
                         for i, g in enumerate(out if isinstance(out, tuple) else (out,)))

        # one class per op, as the custom op's own autograd makes one
        self._function = type(self._name.replace("::", "_"), (torch.autograd.Function,), {
            "forward": staticmethod(forward), "backward": staticmethod(grads)})

    def __call__(self, *args, **kwargs):
        if kwargs or not _eager(args, self._tensors, self._lists):
            return self.op(*args, **kwargs)
        if torch.autograd._profiler_enabled():
            with torch.autograd.profiler.record_function(self._name):
                return self._call(args)
        return self._call(args)

    def _call(self, args):
        if torch.is_grad_enabled() and torch._C._any_requires_grad(*args):
            # an op without a backward goes through the custom op, which says so when backward reaches it
            return self.op(*args) if self._function is None else self._function.apply(*args)
        return self._fn(*args)


def registered_op(name: str):
    """Decorator: ``fn``, which writes none of its inputs, as the registered op ``name`` (see the module's
    docstring)."""
    def wrap(fn):
        return RegisteredOp(name, fn)
    return wrap
