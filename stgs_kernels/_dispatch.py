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

import torch

_PLAIN = (torch.Tensor, torch.nn.Parameter)


def _eager(args) -> bool:
    """True when a call with ``args`` may skip the dispatcher: plain tensors, no mode or transform active."""
    if (torch.compiler.is_compiling() or torch.jit.is_tracing() or torch._C._len_torch_dispatch_stack() > 0
            or torch._C._are_functorch_transforms_active() or torch._C._has_torch_function(args)):
        return False  # the last: a torch function mode, or an argument with __torch_function__ (fx proxies)
    for a in args:
        if isinstance(a, torch.Tensor):
            if type(a) not in _PLAIN or a.is_meta:
                return False  # a subclass, or a meta tensor (the op's fake implementation sizes the outputs)
        elif isinstance(a, (list, tuple)):
            for t in a:
                if isinstance(t, torch.Tensor) and (type(t) not in _PLAIN or t.requires_grad or t.is_meta):
                    return False  # the Function below does not track tensors inside lists; meta: as above
    return True


class RegisteredOp:
    """A custom op (``.op``, a ``torch.library.CustomOpDef``) callable like it, eager calls taken directly. Only
    for ops that write none of their inputs (a direct call would not bump a written input's version counter)."""

    def __init__(self, name: str, fn):
        self.op = torch.library.custom_op(name, fn, mutates_args=())
        self._name = self.op._name
        self._fn = fn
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

        def grads(ctx, *grad_outputs):
            out = backward(ctx, *grad_outputs)
            # a tensor list's gradients (all None: see _eager) are one None for the Function
            return tuple(None if isinstance(g, list) else g for g in (out if isinstance(out, tuple) else (out,)))

        # one class per op, as the custom op's own autograd makes one
        self._function = type(self._name.replace("::", "_"), (torch.autograd.Function,), {
            "forward": staticmethod(forward), "backward": staticmethod(grads)})

    def __call__(self, *args, **kwargs):
        if kwargs or not _eager(args):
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
