"""Registered torch ops, called through torch's dispatcher with public APIs only.

``registered_op(name)`` registers a function as a ``torch.library.custom_op`` (schema, fake tensor, autograd: what
``torch.compile``, ``torch.export``, ``opcheck`` and dispatch modes see) and returns a :class:`RegisteredOp` that
calls it. Outside ``torch.compile`` a call goes through one ``torch.autograd.Function`` per op whose forward calls
the custom op and whose ``setup_context`` and ``backward`` are the op's own. The Function is there for what a custom
op alone gets wrong: forward-mode AD (``torch.func.jvp``, dual tensors) would return zero or missing tangents and
``vmap`` would loop silently; through the Function both raise an error naming the op, and ``torch.func.grad`` /
``vjp`` get the op's reverse-mode derivative. Under ``torch.compile`` and ``torch.jit.trace`` the custom op is
called directly (they record it, with its registered autograd). Inside ``stgs_kernels.cuda_graphs()`` a CUDA call
may instead replay a graph of the op, forward and backward (:mod:`._graphs`).
"""

from __future__ import annotations

import inspect
import typing

import torch

from . import _graphs

_LIST_HINTS = (list[torch.Tensor], typing.List[torch.Tensor], typing.Sequence[torch.Tensor])


def _list_positions(fn) -> tuple:
    """The positions of ``fn``'s parameters annotated as lists of tensors (the custom op's schema reads the same
    annotations)."""
    hints = typing.get_type_hints(fn)
    return tuple(i for i, name in enumerate(inspect.signature(fn).parameters) if hints.get(name) in _LIST_HINTS)


class RegisteredOp:
    """A custom op (``.op``, a ``torch.library.CustomOpDef``), callable like it (see the module's docstring). Only
    for ops that write none of their inputs."""

    def __init__(self, name: str, fn):
        self.op = torch.library.custom_op(name, fn, mutates_args=())
        self.name = name
        self._signature = inspect.signature(fn)
        self._lists = _list_positions(fn)
        self.__doc__ = fn.__doc__
        self.__wrapped__ = fn
        self._backward = self._setup = None
        self._function = self._make_function(None, None)

    def register_fake(self, fake):
        return self.op.register_fake(fake)

    def register_autograd(self, backward, *, setup_context) -> None:
        """``backward(ctx, *grad_outputs)`` and ``setup_context(ctx, inputs, output)`` as for
        ``torch.library.register_autograd``; a tensor list input's gradient is returned as a list of None."""
        self.op.register_autograd(backward, setup_context=setup_context)
        self._backward, self._setup = backward, setup_context
        self._function = self._make_function(backward, setup_context)

    def _make_function(self, backward, setup_context):
        op, name = self.op, self.name

        def forward(*args):
            return op(*args)

        # Function.apply binds its arguments to forward's signature on every call: made once here
        forward.__signature__ = inspect.signature(forward)

        def setup(ctx, inputs, output):
            if setup_context is not None:
                setup_context(ctx, inputs, output)

        def grads(ctx, *grad_outputs):
            if backward is None:
                raise RuntimeError(f"{name} is not differentiable (no autograd formula is registered for it): none of "
                                   f"its inputs may need a gradient, e.g. through a second derivative")
            out = backward(ctx, *grad_outputs)
            # a list input's gradients (a tensor list's Nones, an int list's empty list) are one None for the Function
            return tuple(None if isinstance(g, list) else g for g in (out if isinstance(out, tuple) else (out,)))

        def jvp(ctx, *tangents):
            raise NotImplementedError(f"{name} has no forward-mode derivative (torch.func.jvp, dual tensors); use "
                                      f"reverse mode (backward, torch.func.grad / vjp)")

        def vmap(info, in_dims, *args):
            raise NotImplementedError(f"{name} does not support torch.func.vmap; its inputs take a leading batch "
                                      f"dimension instead")

        # one class per op, as the custom op's own autograd makes one
        return type(name.replace("::", "_"), (torch.autograd.Function,), {
            "forward": staticmethod(forward), "setup_context": staticmethod(setup), "backward": staticmethod(grads),
            "jvp": staticmethod(jvp), "vmap": staticmethod(vmap)})

    def __call__(self, *args, **kwargs):
        if kwargs:
            bound = self._signature.bind(*args, **kwargs)
            bound.apply_defaults()
            args = bound.args
        if torch.compiler.is_compiling() or torch.jit.is_tracing():
            return self.op(*args)
        for i in self._lists:
            if any(isinstance(t, torch.Tensor) and t.requires_grad for t in args[i]):
                # the Function does not track tensors inside lists; the custom op's own autograd does
                return self.op(*args)
        if _graphs.enabled():
            out = _graphs.call(self, args)
            if out is not _graphs.EAGER:
                return out
        return self._function.apply(*args)


def registered_op(name: str):
    """Decorator: ``fn``, which writes none of its inputs, as the registered op ``name`` (see the module's
    docstring)."""
    def wrap(fn):
        return RegisteredOp(name, fn)
    return wrap
