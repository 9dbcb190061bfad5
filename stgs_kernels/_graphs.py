"""Registered ops replayed as CUDA graphs: :func:`cuda_graphs`.

A CUDA call of a registered op costs the host tens of torch calls and Warp launches, often more than its kernels.
Inside ``with cuda_graphs():`` a call whose key has been seen before on this thread runs instead as the replay of
a CUDA graph captured for that key, forward and backward: the call's tensors are copied into the graph's inputs,
the graph is replayed, and its results are copied out. The key is everything a captured graph bakes in: each
tensor's shape, strides, dtype, device and ``requires_grad``, every other argument's value, the grad, autocast and
deterministic modes and the current stream. Values never enter it, so a replay computes what the eager call
would on the same inputs.

An *instance* (a captured forward, its backwards, their buffers in one private memory pool) is leased by a call
that needs gradients until its backward has run or its autograd graph is freed, so calls that overlap (several
forwards, then one backward) take instances of their own, up to ``max_instances`` per key; a call that finds them
all leased runs eagerly. Results are copies the caller owns; the outputs an op marks non-differentiable (state
only its backward reads) are the instance's own buffers, valid until the instance runs again. A backward through
a call whose instance has run again since (``retain_graph=True``, then another forward) raises an error. A key
whose capture fails (an op that waits for the GPU, say) runs eagerly from then on, with one warning.
"""

from __future__ import annotations

import contextlib
import os
import threading
import warnings
from typing import Optional

import torch

# returned by :func:`call` where the call must run eagerly
EAGER = object()

DEFAULT_MAX_INSTANCES = 2
MAX_KEYS = 64  # keys kept per process at most; the least recently used key without a leased instance goes first


class _Settings(threading.local):
    enabled = False
    max_instances = DEFAULT_MAX_INSTANCES
    capturing = False  # inside a capture or its warm-up: nested registered ops run as they are


_settings = _Settings()


@contextlib.contextmanager
def cuda_graphs(enabled: bool = True, *, max_instances: int = DEFAULT_MAX_INSTANCES):
    """Within the block, on this thread, CUDA calls of this library's ops replay CUDA graphs (see the module's
    docstring): the first call of a key runs eagerly, the second captures the key's graph, later ones replay it.
    ``enabled=False`` turns graphs off within the block (inside an enclosing one, say). ``max_instances`` (>= 1):
    instances per key, i.e. calls of one key whose backward may be pending at once. Graphs and their memory stay
    cached after the block, for the next one; :func:`clear_cuda_graphs` frees them. CPU calls, ``torch.compile``
    and calls whose tensor lists need gradients run as they are."""
    if isinstance(max_instances, bool) or not isinstance(max_instances, int) or max_instances < 1:
        raise ValueError(f"max_instances must be an integer >= 1, got {max_instances!r}")
    before = _settings.enabled, _settings.max_instances
    _settings.enabled, _settings.max_instances = bool(enabled), max_instances
    try:
        yield
    finally:
        _settings.enabled, _settings.max_instances = before


def enabled() -> bool:
    """Whether registered ops on this thread try graphs (:func:`cuda_graphs`) now."""
    return _settings.enabled and not _settings.capturing


@contextlib.contextmanager
def ops_as_they_are():
    """Within the block, on this thread, registered ops run eagerly: inside a capture, its warm-up and a backward
    run on a graphed call's saved state (a graph inside a graph would copy that state in again)."""
    before = _settings.capturing
    _settings.capturing = True
    try:
        yield
    finally:
        _settings.capturing = before


_lock = threading.Lock()
_entries: dict = {}  # key -> _Entry, in least-recently-used order
_counts = {"eager": 0, "captures": 0, "replays": 0, "backward_captures": 0, "backward_replays": 0, "failures": 0}


def clear_cuda_graphs() -> None:
    """Drop every cached graph whose instances are not leased, and with them their memory pools."""
    with _lock:
        for key in [k for k, e in _entries.items() if not e.leased()]:
            del _entries[key]


def graph_counts() -> dict:
    """Process-wide counts since the start: calls run eagerly under :func:`cuda_graphs`, forward and backward
    captures and replays, failed captures."""
    with _lock:
        return dict(_counts)


def _count(name: str) -> None:
    with _lock:
        _counts[name] += 1


# ------------------------------------------------------------------------------------------------ graph kinds
# How a device captures and replays. CUDA's is torch's CUDA graph; ``stgs_kernels.testing.cpu_graph_replay`` adds
# a CPU kind that reruns the call into the same buffers, so that the bookkeeping here is tested without a GPU.

class _CudaGraph:
    """A CUDA graph of ``fn()``, captured on a side stream after one warm-up call there. One capture at a time
    in the process: two threads capturing at once would meet on the side stream, or one's work would land in the
    other's capture."""

    _streams: dict = {}
    _capture_lock = threading.Lock()

    def __init__(self, fn, device: torch.device, pool=None):
        with self._capture_lock:
            self._capture(fn, device, pool)

    def _capture(self, fn, device: torch.device, pool) -> None:
        stream = self._streams.get(device.index)
        if stream is None:
            stream = self._streams.setdefault(device.index, torch.cuda.Stream(device))
        current = torch.cuda.current_stream(device)
        stream.wait_stream(current)
        with torch.cuda.stream(stream):
            fn()  # warm-up: kernels loaded and plans made outside the capture
        current.wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph, pool=pool, stream=stream, capture_error_mode="thread_local"):
            self.outputs = fn()

    def pool(self):
        return self.graph.pool()

    def replay(self) -> None:
        self.graph.replay()


GRAPH_KINDS = {"cuda": _CudaGraph}


# ------------------------------------------------------------------------------------------------ keys


def _meta(x):
    """What a graph bakes in of one argument (a tensor's layout, a list's elements, any other value)."""
    if isinstance(x, torch.Tensor):
        return x.shape, x.stride(), x.dtype, x.device, x.requires_grad
    if isinstance(x, (list, tuple)):
        return tuple(_meta(y) for y in x)
    return x


def _device(args) -> Optional[torch.device]:
    for a in args:
        if isinstance(a, torch.Tensor):
            return a.device
        if isinstance(a, (list, tuple)):
            for t in a:
                if isinstance(t, torch.Tensor):
                    return t.device
    return None


def _modes(device: torch.device) -> tuple:
    stream = torch.cuda.current_stream(device).cuda_stream if device.type == "cuda" else None
    return (torch.is_grad_enabled(), torch.is_inference_mode_enabled(), torch.is_autocast_enabled(device.type),
            torch.get_autocast_dtype(device.type), torch.are_deterministic_algorithms_enabled(), stream)


def _static(x):
    """A buffer of ``x``'s layout (a dense one where ``x`` overlaps itself or has gaps), or ``x`` itself."""
    if isinstance(x, torch.Tensor):
        return torch.empty_like(x, requires_grad=False)
    if isinstance(x, (list, tuple)):
        return type(x)(_static(y) for y in x)
    return x


def _fill(static, x) -> None:
    """Copies the tensors of ``x`` into the buffers ``static`` (not where a tensor is its buffer already, or empty)."""
    if isinstance(x, torch.Tensor):
        if x.numel() and (x.data_ptr() != static.data_ptr() or x.stride() != static.stride()):
            static.copy_(x)
    elif isinstance(x, (list, tuple)):
        for s, y in zip(static, x):
            if s is not None:
                _fill(s, y)


# ------------------------------------------------------------------------------------------------ instances


class _RecordingContext:
    """Stands in for autograd's ``ctx`` in an op's ``setup_context`` and ``backward`` when they run inside a
    graph: it keeps what they save, mark and set, and reads back as they expect."""

    def __init__(self, needs_input_grad: tuple):
        self.needs_input_grad = needs_input_grad
        self.materialize_grads = True
        self.non_differentiable: tuple = ()
        self._saved: tuple = ()

    def save_for_backward(self, *tensors) -> None:
        self._saved = tensors

    @property
    def saved_tensors(self) -> tuple:
        return self._saved

    def mark_non_differentiable(self, *tensors) -> None:
        self.non_differentiable = self.non_differentiable + tensors

    def set_materialize_grads(self, value: bool) -> None:
        self.materialize_grads = bool(value)

    def mark_dirty(self, *tensors) -> None:
        raise RuntimeError("an op replayed as a CUDA graph may not write its inputs")


class _Instance:
    """One captured forward of a key, its backwards (by their output gradients' layouts) and their buffers."""

    def __init__(self):
        self.graph = None
        self.args = None  # the static inputs, as the op takes them
        self.outputs: tuple = ()
        self.single = False  # the op returns one tensor, not a tuple
        self.kept: tuple = ()  # per output: returned as it is (non-differentiable state), not copied
        self.copied: tuple = ()  # the positions of the other outputs
        self.zeros: dict = {}  # per kept output, the zero gradient an op that materialises gradients is given
        self.context: Optional[_RecordingContext] = None
        self.backwards: dict = {}
        self.leased = False
        self.runs = 0  # forward replays so far: a backward checks that its forward's are still the latest


class _Entry:
    def __init__(self):
        self.instances: list = []
        self.failed: Optional[str] = None
        self.said_full = False  # whether a call that found every instance leased has been warned about

    def leased(self) -> bool:
        return any(i.leased for i in self.instances)

    def lease(self, max_instances: int) -> Optional[_Instance]:
        """A free instance (marked leased), a new one while fewer than ``max_instances`` exist, or None."""
        for inst in self.instances:
            if not inst.leased:
                inst.leased = True
                return inst
        if len(self.instances) >= max_instances:
            return None
        inst = _Instance()
        inst.leased = True
        self.instances.append(inst)
        return inst


class _Lease:
    """Keeps an instance leased while the autograd graph of the call holds this object (on its ``ctx``)."""

    __slots__ = ("instance",)

    def __init__(self, instance: _Instance):
        self.instance = instance

    def release(self) -> None:
        if self.instance is not None:
            self.instance.leased = False
            self.instance = None

    def __del__(self):
        self.release()


def _lease_for(key, max_instances: int) -> tuple:
    """``(entry, instance)`` for a call of ``key``: the key's entry (made most recently used) and an instance leased
    from it; ``(None, None)`` the first time the key is seen (it is then recorded), ``(entry, None)`` where the
    key's capture failed or every instance is leased."""
    with _lock:
        entry = _entries.pop(key, None)
        if entry is None:
            _entries[key] = _Entry()
            while len(_entries) > MAX_KEYS:
                old = next((k for k, e in _entries.items() if not e.leased()), None)
                if old is None:
                    break
                del _entries[old]
            _counts["eager"] += 1
            return None, None
        _entries[key] = entry
        inst = None if entry.failed is not None else entry.lease(max_instances)
        if inst is None:
            _counts["eager"] += 1
        return entry, inst


def _capture(op, inst: _Instance, args, device, needs_grad: tuple) -> None:
    kind = GRAPH_KINDS[device.type]
    inst.args = tuple(_static(a) for a in args)
    _fill(inst.args, args)

    def run():
        with torch.no_grad():
            out = op.op(*inst.args)
        return out

    with ops_as_they_are():
        inst.graph = kind(run, device)
    out = inst.graph.outputs
    inst.single = isinstance(out, torch.Tensor)
    inst.outputs = (out,) if inst.single else tuple(out)
    if op._setup is not None:
        # what the op saves and marks, also where no gradient is needed: its non-differentiable outputs are state
        # for its backward, which the caller never reads, and so are not copied out
        ctx = _RecordingContext(needs_grad)
        op._setup(ctx, inst.args, out)
        inst.context = ctx
        marked = {id(t) for t in ctx.non_differentiable}
        inst.kept = tuple(id(o) in marked for o in inst.outputs)
    else:
        inst.kept = (False,) * len(inst.outputs)
    inst.copied = tuple(i for i, kept in enumerate(inst.kept) if not kept)


def _copy(t: torch.Tensor) -> torch.Tensor:
    """A result the caller owns: a copy (an empty tensor has nothing to overwrite, so it is handed out as it is)."""
    return t.clone() if t.numel() else t.detach()


def _results(inst: _Instance, copies=None):
    """The call's outputs, as the op returns them: the kept ones as the instance's buffers, the others its
    ``copies`` (made here without)."""
    if copies is None:
        copies = [_copy(inst.outputs[i]) for i in inst.copied]
    out = [o.detach() if kept else None for o, kept in zip(inst.outputs, inst.kept)]
    for i, t in zip(inst.copied, copies):
        out[i] = t
    return out[0] if inst.single else tuple(out)


def _why(e: Exception) -> str:
    """A failed capture's error in one line, for its warning."""
    return f"{type(e).__name__}: {e}".splitlines()[0][:200]


def call(op, args: tuple):
    """``op(*args)`` (a :class:`._dispatch.RegisteredOp`) through a graph, or :data:`EAGER` where it must run
    eagerly (the first call of its key, a CPU call, all instances leased, a failed capture)."""
    device = _device(args)
    if device is None or device.type not in GRAPH_KINDS:
        return EAGER
    grad = torch.is_grad_enabled()
    needs_grad = tuple(grad and isinstance(a, torch.Tensor) and a.requires_grad for a in args)
    wrt = tuple(i for i, need in enumerate(needs_grad) if need)  # the inputs that need a gradient
    if wrt and op._setup is None:
        return EAGER  # the eager call raises the op's own error
    try:
        key = (op.name, tuple(_meta(a) for a in args), _modes(device))
        hash(key)
    except TypeError:  # an argument that cannot be a key: never graphed
        return EAGER
    entry, inst = _lease_for(key, _settings.max_instances)
    if inst is None:
        if entry is not None and entry.failed is None and not entry.said_full:
            entry.said_full = True
            warnings.warn(f"{op.name}: more calls of one key awaited their backward at once than "
                          f"max_instances={_settings.max_instances} allows; the extra ones run eagerly (raise "
                          f"max_instances in cuda_graphs() to the number of such calls in a step)", RuntimeWarning,
                          stacklevel=3)
        return EAGER
    try:
        if inst.graph is None:
            try:
                _capture(op, inst, args, device, needs_grad)
            except Exception as e:  # noqa: BLE001 (any capture failure: eager from now on, said once)
                entry.failed = _why(e)
                with _lock:
                    entry.instances.remove(inst)
                _count("failures")
                warnings.warn(f"{op.name}: not captured as a CUDA graph, runs eagerly for calls of this key "
                              f"({entry.failed})", RuntimeWarning, stacklevel=3)
                inst.leased = False
                return EAGER
            _count("captures")
        else:
            _fill(inst.args, args)
        inst.graph.replay()
        inst.runs += 1
        _count("replays")
        if not wrt:
            return _results(inst)
        # through autograd only the inputs that need a gradient and the outputs copied out: the fewer a
        # Function's inputs and outputs, the less its apply costs
        try:
            return _results(inst, _Replay.apply(_Call(op, inst, wrt), *(args[i] for i in wrt)))
        except BaseException:
            inst.leased = False
            raise
    finally:
        if not wrt:
            inst.leased = False


class _Call:
    """What :class:`_Replay` needs of a call: the op and its leased instance, as it was when the call ran."""

    __slots__ = ("op", "inst", "runs", "wrt")

    def __init__(self, op, inst: _Instance, wrt: tuple):
        self.op, self.inst, self.runs, self.wrt = op, inst, inst.runs, wrt


class _Replay(torch.autograd.Function):
    """A replayed call in autograd: its forward hands out the results the replay left (:func:`call` ran it), its
    backward replays the instance's backward graph for the output gradients' layouts (captured on first need)."""

    @staticmethod
    def forward(ctx, c: _Call, *tensors):
        inst = c.inst
        ctx.call = c
        ctx.lease = _Lease(inst)
        ctx.set_materialize_grads(inst.context.materialize_grads)
        return tuple(_copy(inst.outputs[i]) for i in inst.copied)

    @staticmethod
    def backward(ctx, *grads):
        c = ctx.call
        inst, op = c.inst, c.op
        if inst.runs != c.runs:
            raise RuntimeError(f"{op.name}: backward through a call replayed as a CUDA graph whose graph has run "
                               f"again since (retain_graph=True, then another forward); run that call outside "
                               f"stgs_kernels.cuda_graphs(), or backward before the next forward")
        # the op's backward takes a gradient per output: the kept ones get none (or zeros, where the op asks
        # for materialised gradients)
        full = [None] * len(inst.outputs)
        for i, g in zip(inst.copied, grads):
            full[i] = g
        if inst.context.materialize_grads:
            for i, kept in enumerate(inst.kept):
                if kept:
                    if i not in inst.zeros:
                        inst.zeros[i] = torch.zeros_like(inst.outputs[i])
                    full[i] = inst.zeros[i]
        if torch.is_grad_enabled():  # create_graph: as the eager backward would (which raises for these ops)
            out = _eager_backward(op, inst, tuple(full), c.wrt)
        else:
            out = _replay_backward(op, inst, tuple(full), c.wrt)
        ctx.lease.release()
        return (None, *(None if isinstance(g, list) else g for g in out))

    @staticmethod
    def jvp(ctx, *tangents):
        raise NotImplementedError(f"{ctx.call.op.name} has no forward-mode derivative (torch.func.jvp, dual "
                                  f"tensors); use reverse mode (backward, torch.func.grad / vjp)")


def _eager_backward(op, inst: _Instance, grads: tuple, wrt: tuple) -> tuple:
    """The op's backward run as it is on the instance's saved state: the gradients of its inputs at ``wrt``."""
    with ops_as_they_are():
        out = op._backward(inst.context, *grads)
    out = out if isinstance(out, tuple) else (out,)
    return tuple(out[i] for i in wrt)


def _replay_backward(op, inst: _Instance, grads: tuple, wrt: tuple) -> tuple:
    """The gradients of the op's inputs at ``wrt`` (copies) from ``grads``, one per output (None: none). A
    backward whose capture fails runs eagerly on the instance's saved state, for this key from then on."""
    key = tuple(None if g is None else _meta(g) for g in grads)
    graph = inst.backwards.get(key, _UNSEEN)
    if graph is None:
        return _eager_backward(op, inst, grads, wrt)
    if graph is _UNSEEN:
        zeros = tuple(inst.zeros.values())  # never written: the graph may read them where they are
        statics = tuple(None if g is None else g if any(g is z for z in zeros) else _static(g) for g in grads)
        _fill(statics, grads)
        device = next(t.device for t in inst.outputs)

        def run():
            out = op._backward(inst.context, *statics)
            return out if isinstance(out, tuple) else (out,)

        try:
            with ops_as_they_are():
                graph = GRAPH_KINDS[device.type](run, device, pool=inst.graph.pool())
        except Exception as e:  # noqa: BLE001 (any capture failure: eager from now on, said once)
            inst.backwards[key] = None
            _count("failures")
            warnings.warn(f"{op.name}: its backward was not captured as a CUDA graph, runs eagerly for calls of "
                          f"this key ({_why(e)})", RuntimeWarning, stacklevel=2)
            return _eager_backward(op, inst, grads, wrt)
        graph.statics = statics
        inst.backwards[key] = graph
        _count("backward_captures")
    else:
        _fill(graph.statics, grads)
    graph.replay()
    _count("backward_replays")
    out = graph.outputs
    return tuple(_copy(out[i]) if isinstance(out[i], torch.Tensor) else out[i] for i in wrt)


_UNSEEN = object()  # a backward key not captured yet


def _reset_after_fork() -> None:
    global _lock
    _lock = threading.Lock()
    _entries.clear()
    _CudaGraph._streams.clear()
    _CudaGraph._capture_lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)
