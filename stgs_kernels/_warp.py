"""Warp runtime glue shared by every kernel family: init, devices, streams, launches.

Kernel modules never import torch; op modules never touch Warp except through these helpers.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys
import threading
from typing import Optional

import torch
import warp as wp

from . import _cpu_split
from ._checks import HALF, bounded_cache
from ._overloads import concrete

_ready = False


def process_cache_dir(env=os.environ, configured=None):
    """The kernel cache directory of this process, or None for Warp's default. Under ``torchrun`` with several
    local processes (``LOCAL_RANK``, ``LOCAL_WORLD_SIZE`` > 1) each rank compiles into its own
    ``<WARP_CACHE_PATH or ~/.cache/warp>/rank<i>``, so that processes never race on one cache; a directory set
    by the user (``configured``) always wins."""
    if configured is not None or "LOCAL_RANK" not in env or int(env.get("LOCAL_WORLD_SIZE", "1")) <= 1:
        return configured
    base = env.get("WARP_CACHE_PATH") or os.path.join(os.path.expanduser("~"), ".cache", "warp")
    return os.path.join(base, f"rank{int(env['LOCAL_RANK'])}")


def ensure_init() -> None:
    """Initialise Warp once, with a kernel cache of its own per ``torchrun`` process
    (:func:`process_cache_dir`). Warp's own settings (its log level among them) are left as the user has them."""
    global _ready
    if not _ready:
        # no effect if the user's code initialised Warp first (then its cache setting stands)
        wp.config.kernel_cache_dir = process_cache_dir(configured=wp.config.kernel_cache_dir)
        if os.environ.get("STGS_DEBUG"):
            wp.init()
        else:
            with _without_driver_warning():
                wp.init()
        _ready = True


def quiet_warp(verbose: bool = False) -> None:
    """For scripts (the command line, the examples): Warp's banner and its per-module load lines off, its warnings
    and errors kept; with ``verbose`` all of Warp's messages, its missing-driver warning on a machine without a GPU
    too (``STGS_DEBUG=1``). The library's own calls never change Warp's settings."""
    if verbose:
        os.environ["STGS_DEBUG"] = "1"
    elif hasattr(wp, "LOG_WARNING"):  # older Warp: its banner always
        wp.config.log_level = wp.LOG_WARNING


# what Warp's native code prints on a machine without an NVIDIA driver, where it runs on the CPU as asked
_DRIVER_WARNING = b"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"


class _without_driver_warning:
    """Within the block, the lines the process writes to its standard error (file descriptor 2, where Warp's
    native code writes) are held back, then written out but for Warp's missing-driver warning: a machine without
    a GPU runs the kernels on the CPU as asked, and need not be told so each time (``STGS_DEBUG=1`` shows it).
    Where descriptor 2 cannot be redirected, nothing is held back."""

    def __enter__(self):
        import tempfile

        self._saved = None
        try:
            sys.stderr.flush()
            self._file = tempfile.TemporaryFile()
            self._saved = os.dup(2)
            os.dup2(self._file.fileno(), 2)
        except (OSError, ValueError, AttributeError):
            self._saved = None
        return self

    def __exit__(self, *exc):
        if self._saved is None:
            return False
        try:
            sys.stderr.flush()
        except (OSError, ValueError, AttributeError):
            pass
        os.dup2(self._saved, 2)
        os.close(self._saved)
        self._file.seek(0)
        kept = [line for line in self._file.read().splitlines(keepends=True) if not line.startswith(_DRIVER_WARNING)]
        self._file.close()
        if kept:
            os.write(2, b"".join(kept))
        return False


_devices: dict = {}


def device_of(t: torch.Tensor):
    """The Warp device of a tensor (looked up once per torch device)."""
    dev = _devices.get(t.device)
    if dev is None:
        if t.device.type not in ("cpu", "cuda"):
            # meta tensors reach a kernel only where an output's size depends on the values (the rulebook)
            raise ValueError(f"the kernels run on CPU and CUDA tensors, got a tensor on {t.device}"
                             + (" (this op's output size depends on its inputs' values, which meta tensors lack)"
                                if t.device.type == "meta" else "; move the inputs to the CPU or a CUDA device"))
        ensure_init()
        dev = _devices[t.device] = wp.device_from_torch(t.device)
    return dev


_streams: dict = {}
# torch's current stream on a device as its raw cudaStream_t, without building a torch.cuda.Stream object (which
# every launch would otherwise do); None where this torch lacks it
_raw_stream = getattr(torch._C, "_cuda_getCurrentRawStream", None)


def torch_stream(t: torch.Tensor):
    """The Warp handle of torch's current CUDA stream on ``t``'s device (made once per stream; the handle keeps
    the torch stream alive, and the table is emptied when it reaches 64 entries). Looked up by the raw stream,
    so that a launch on a known stream builds no torch stream object."""
    index = t.device.index
    if _raw_stream is not None and index is not None:
        handle = _streams.get((index, _raw_stream(index)))
        if handle is not None:
            return handle
    stream = torch.cuda.current_stream(t.device)
    key = (stream.device_index, stream.cuda_stream)
    handle = _streams.get(key)
    if handle is None:
        if len(_streams) >= 64:
            _streams.clear()
        handle = _streams[key] = wp.stream_from_torch(stream)
    return handle


def dense(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself, or a compact copy when it has broadcast (zero) strides, as autograd's gradients may."""
    if t.numel() > 0 and 0 in t.stride():
        return t.contiguous()
    return t


def dense_rows(t: torch.Tensor) -> torch.Tensor:
    """:func:`dense`, and on CUDA also a compact copy when the last dimension is not contiguous. For gradients of
    the ``[B, C, X, Y, Z]`` outputs, which are channels-last views: a gradient laid out ``[B, C, X, Y, Z]``-
    contiguous (what a loss or ``torch.randn`` of the shape gives) makes every read of a voxel's channels a
    strided, uncoalesced gather on the GPU, and one copy costs less. The serial CPU walks neighbouring voxels
    of each channel plane in turn, which its caches serve, so it reads such a gradient in place."""
    if t.is_cuda and t.numel() > 0 and t.stride(-1) != 1:
        return t.contiguous()
    return dense(t)


def scalar(dtype: torch.dtype, value: float):
    """A Warp scalar of the kernel precision matching ``dtype``."""
    return wp.float64(value) if dtype == torch.float64 else wp.float32(value)


_grids: dict = {}
_grids_as_given: dict = {}  # the same structs by the arguments as the op passed them (no conversions per call)
_grid_types: set = set()  # the Python types of grid_arg's structs (recorded launches know them by these)


def grid_arg(origin, voxel, shape, dtype: torch.dtype):
    """The kernels' grid struct (``grid_kernels.Grid32`` / ``Grid64``, matching ``dtype``) of a grid with minimum
    corner ``origin``, voxel edge ``voxel`` (one number, or one per axis) and ``shape`` voxels per axis. Made once
    per grid and precision (a :func:`~stgs_kernels._checks.bounded_cache`), so that a recorded launch sees the
    same object again and need not pack it anew; kernels only read it. Looked up first by the arguments as given
    (an op passes the same lists call after call), then by their values as floats and ints."""
    given = (tuple(origin), tuple(voxel) if isinstance(voxel, (tuple, list)) else voxel, tuple(shape),
             dtype == torch.float64)
    return bounded_cache(_grids_as_given, given, lambda: _grid_struct(origin, voxel, shape, dtype))


def _grid_struct(origin, voxel, shape, dtype: torch.dtype):
    """:func:`grid_arg`'s struct, found by the grid's values as floats and ints (made on first use)."""
    voxel = tuple(float(v) for v in voxel) if isinstance(voxel, (tuple, list)) else (float(voxel),) * 3
    key = (tuple(float(v) for v in origin), voxel, tuple(int(s) for s in shape), dtype == torch.float64)

    def make():
        from .grid_kernels import Grid32, Grid64

        wide = key[3]
        vec = wp.vec3d if wide else wp.vec3f
        grid = (Grid64 if wide else Grid32)()
        grid.origin, grid.voxel, grid.shape = vec(*key[0]), vec(*key[1]), wp.vec3i(*key[2])
        _grid_types.add(type(grid))
        return grid

    return bounded_cache(_grids, key, make)


HALF_DTYPES = HALF  # torch dtypes that kernels registered with ``half_storage`` read as stored
_HALF = dict(zip(HALF, (wp.float16, wp.bfloat16)))  # their Warp storage types


def concrete_kernel(kernel, dtype: torch.dtype, storage: Optional[torch.dtype] = None):
    """The float32 or float64 instance (matching ``dtype``) of a generic kernel; with ``storage`` float16 or
    bfloat16 (and ``dtype`` float32), the instance that reads those inputs in half precision."""
    scalar = wp.float64 if dtype == torch.float64 else wp.float32
    if storage in _HALF and scalar == wp.float32:
        return concrete(kernel, (scalar, _HALF[storage]))
    return concrete(kernel, scalar)


def grid_stride_threads(t: torch.Tensor, split: bool = False) -> int:
    """How many threads a grid-stride launch uses: enough to fill a GPU; on the CPU one, or with ``split`` (a
    launch cut into ranges that run at once, :func:`launch`) one per core."""
    dev = device_of(t)
    if dev.is_cpu:
        return _cpu_split.cpu_threads() if split else 1
    return int(dev.sm_count) * 1024


def lanes(arg_type) -> int:
    """Scalars per element of an array argument's type: 1 for arrays of scalars, n for arrays of n-vectors. A
    tensor passed to an array of n-vectors is read with its last dimension grouped in n's (``[..., C]`` as
    ``[..., C / n]`` vectors): the kernel loads n neighbouring scalars in one access."""
    dtype = arg_type.dtype
    return int(dtype._length_) if wp.types.type_is_vector(dtype) else 1


def _layout(t: torch.Tensor, n: int):
    """(shape, byte strides) of the array of n-vectors (n = 1: scalars) a tensor is read as."""
    size = t.element_size()
    if n == 1:
        return t.shape, [s * size for s in t.stride()]
    return (*t.shape[:-1], t.shape[-1] // n), [s * size for s in t.stride()[:-1]] + [n * size]


def _data_ptr(t: torch.Tensor) -> int:
    """``t.data_ptr()``, or a ``TypeError`` saying why a tensor without storage cannot reach a kernel."""
    try:
        return t.data_ptr()
    except RuntimeError:
        raise TypeError("a tensor without storage reached a Warp kernel outside a registered op: a torch.func "
                        "transform (vmap, jvp, grad) or a tensor subclass around a computation whose output sizes "
                        "depend on values (such as gaussian_neighbours' rulebook build); call it outside the "
                        "transform and pass its result in") from None


def _descriptor(x, held: list, n: int = 1):
    """A torch tensor -> zero-copy Warp array descriptor (broadcast tensors compacted first) of scalars, or of
    n-vectors (:func:`lanes`); anything else as it is. ``held`` keeps every tensor alive until the launch is
    queued (descriptors do not)."""
    if not isinstance(x, torch.Tensor):
        return x
    t = dense(x)
    held.append(t)
    make = _array_descriptor_type()
    if make is None:
        if n > 1:
            dtype = wp.types.vector(n, wp.dtype_from_torch(t.dtype))
            return wp.from_torch(t.unflatten(-1, (-1, n)), dtype=dtype, requires_grad=False, return_ctype=True)
        return wp.from_torch(t, requires_grad=False, return_ctype=True)
    shape, strides = _layout(t, n)
    return make(_data_ptr(t), 0, t.dim(), shape, strides)


@functools.cache
def _array_descriptor_type():
    """The ctypes class of Warp's array descriptors, to build one directly from a tensor's pointer, shape and
    byte strides: what ``wp.from_torch(t, return_ctype=True)`` builds, without its dtype lookups. The class is
    not public, so it is taken from one ``from_torch`` descriptor and checked against it byte for byte;
    ``None`` (use ``from_torch``) if a Warp version builds it differently."""
    probe = torch.zeros(2, 3, dtype=torch.float32)[:, 1:]
    want = wp.from_torch(probe, requires_grad=False, return_ctype=True)
    cls = type(want)
    try:
        got = cls(probe.data_ptr(), 0, 2, probe.shape, [s * 4 for s in probe.stride()])
    except Exception:  # another constructor: keep Warp's own path
        return None
    return cls if bytes(memoryview(got)) == bytes(memoryview(want)) else None


_module_locks: dict = {}


def _cpu_lock(module) -> threading.Lock:
    """The lock that serialises CPU launches of one Warp module's kernels.

    On x86-64, Warp's CPU code keeps the tile arena of the running kernel in a static variable of the
    module's compiled code (LLVM's JIT has no thread-local storage), so two threads running kernels of one
    module at once would allocate tiles in each other's stack frames. Launches of different modules, and
    all CUDA launches, stay concurrent."""
    lock = _module_locks.get(id(module))
    if lock is None:  # dict.setdefault is atomic: two first callers get the same lock
        lock = _module_locks.setdefault(id(module), threading.Lock())
    return lock


def launch(kernel, dim: int, inputs: list, like: torch.Tensor, adjoint: bool = False, adj_inputs=None,
           block_dim: int = 0, split: Optional[str] = None, summed: tuple = ()) -> None:
    """Launch a concrete ``kernel`` on ``like``'s device, on torch's current stream for CUDA tensors.

    ``inputs`` (and ``adj_inputs``) mix torch tensors, passed zero-copy as arrays, and scalars. Outputs must be
    tensors allocated by the caller (never broadcast views). ``block_dim`` > 0 launches the kernel tiled:
    ``dim`` blocks of ``block_dim`` threads, ``wp.tid()`` = (block, lane); on the CPU a block is one thread
    unless ``wp.config.enable_cpu_blocks`` is set (the kernel must read ``wp.block_dim()``); an untiled launch
    runs in blocks of the size its kernel's module declares (:func:`module_block_dim`). A tensor of the
    wrong rank or dtype for its argument, or a wrong number of arguments, raises ``TypeError``.

    ``split`` names the kernel's offset argument, for a kernel whose thread i is ``wp.tid() + first``
    (``inputs`` holds 0 there; not for tiled or adjoint launches): on the CPU the ``dim`` threads are then cut
    into contiguous ranges, one per core (:mod:`._cpu_split`), launched at once, each with its range's first
    thread there. The outputs named in ``summed`` are those the kernel adds to where another range's threads
    may add too (Warp's CPU atomics are plain adds): every range but the first adds to a zeroed copy, and the
    copies are added to the output at the end."""
    if split is not None and (block_dim > 0 or adjoint):
        raise TypeError(f"kernel {kernel.key}: a split launch is neither tiled nor adjoint")
    dev = device_of(like)
    if dim <= 0:
        return
    if dev.is_cuda:
        _cuda_launch(kernel, dim, inputs, adj_inputs, dev, torch_stream(like), adjoint, block_dim)
    else:
        with _cpu_lock(kernel.module):
            if split is None:
                _cpu_launch(kernel, dim, inputs, adj_inputs, dev, None, adjoint, block_dim)
            else:
                _split_cpu_launch(kernel, dim, inputs, dev, split, summed)


@functools.lru_cache(maxsize=None)
def _argument_index(kernel, name: str) -> int:
    labels = [a.label for a in kernel.adj.args]
    if name not in labels:
        raise TypeError(f"kernel {kernel.key} has no argument {name!r}")
    return labels.index(name)


def _split_cpu_launch(kernel, dim: int, inputs: list, dev, split: str, summed: tuple) -> None:
    """:func:`launch`'s ``split`` on the CPU; the caller holds the module's lock (:func:`_cpu_lock`) for all
    ranges: kernels of one module must not run beside a tiled one of it, and a split kernel is never tiled."""
    offset = _argument_index(kernel, split)
    outputs = [_argument_index(kernel, name) for name in summed]
    copy_bytes = sum(inputs[i].numel() * inputs[i].element_size() for i in outputs)
    parts = _cpu_split.ranges(dim, _cpu_split.parts_for(dim, copy_bytes))
    copies = [[torch.zeros_like(inputs[i]) for i in outputs] for _ in parts[1:]]

    def run_range(k: int, first: int, count: int) -> None:
        args = list(inputs)
        args[offset] = first
        if k > 0:
            for i, copy in zip(outputs, copies[k - 1]):
                args[i] = copy
        _cpu_launch(kernel, count, args, None, dev, None, False, 0)

    _cpu_split.run(parts, run_range)
    for i, j in enumerate(outputs):
        for copy in copies:
            inputs[j].add_(copy[i])


def _new_locks_after_fork() -> None:
    """In a forked child: fresh locks, since a lock some other thread of the parent held when it forked stays held
    in the child for good (only the forking thread lives on there)."""
    global _wp_launch_lock
    _module_locks.clear()
    _wp_launch_lock = threading.Lock()


# Taken around every CPU launch that goes through wp.launch (the ranges of a split launch run in several threads
# at once): wp.launch loads (or compiles) the module on its first call anywhere, and again where the CPU's block
# setting changed, and Warp's module loading is not thread-safe (two threads loading one module at once crash
# the process). Recorded
# launches go through wp.launch only when a thread records one; direct launches every time (on the CPU they
# then take turns, split or not: they are kept for comparisons).
_wp_launch_lock = threading.Lock()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_new_locks_after_fork)


def _direct_launch(kernel, dim, inputs, adj_inputs, dev, stream, adjoint, block_dim) -> None:
    """One ``wp.launch`` (or ``wp.launch_tiled``) with every argument packed anew (``benchmarks/peers.py
    --direct-launches`` / ``--recorded-launches`` pick one way for both devices, to compare them)."""
    held: list = []
    args = _arguments(kernel, inputs, held)
    adj = _arguments(kernel, adj_inputs, held) if adj_inputs is not None else []
    if dev.is_cpu:
        with _wp_launch_lock:
            _wp_launch(kernel, dim, args, adj, dev, stream, adjoint, block_dim, record=False)
    else:
        _wp_launch(kernel, dim, args, adj, dev, stream, adjoint, block_dim, record=False)


@functools.lru_cache(maxsize=None)
def module_block_dim(module) -> Optional[int]:
    """The block size a Warp module's kernels launch with: the ``LAUNCH_BLOCK_DIM`` its Python module declares,
    or None (Warp's default, 256). Warp builds a module once per block size, so one size per module is what
    :func:`compile_kernels` and ``benchmarks/cuda_cache.py`` build ahead of time."""
    return getattr(sys.modules.get(module.name), "LAUNCH_BLOCK_DIM", None)


def _wp_launch(kernel, dim, args, adj, dev, stream, adjoint, block_dim, record: bool):
    """``wp.launch`` (``wp.launch_tiled`` for ``block_dim`` > 0) of packed arguments; with ``record`` the
    launch is returned, not run. An untiled launch runs in blocks of its module's size (:func:`module_block_dim`)."""
    if block_dim > 0:
        return wp.launch_tiled(kernel, dim=[dim], block_dim=block_dim, inputs=args, device=dev, stream=stream,
                               adjoint=adjoint, adj_inputs=adj, record_cmd=record)
    return wp.launch(kernel, dim=dim, inputs=args, device=dev, stream=stream, adjoint=adjoint, adj_inputs=adj,
                     record_cmd=record, block_dim=module_block_dim(kernel.module))


def _arguments(kernel, values: list, held: list) -> list:
    """Launch arguments: each tensor checked against its argument's rank and dtype and passed as an array
    descriptor (``held`` keeps the tensors alive until the launch is queued; descriptors do not), anything
    else as it is."""
    if len(values) != len(kernel.adj.args):
        raise TypeError(f"kernel {kernel.key} takes {len(kernel.adj.args)} arguments, got {len(values)}")
    out = []
    for x, arg in zip(values, kernel.adj.args):
        if isinstance(x, torch.Tensor):
            x = _descriptor(x, held, _check_array(kernel, arg, x))
        out.append(x)
    return out


def _check_array(kernel, arg, t: torch.Tensor) -> int:
    """Refuses a tensor that does not fit the array argument ``arg``; returns its :func:`lanes`."""
    if not wp.types.is_array(arg.type):
        raise TypeError(f"kernel {kernel.key}: argument {arg.label} is not an array, got a tensor")
    if t.dim() != arg.type.ndim:
        raise TypeError(f"kernel {kernel.key}: argument {arg.label} must be an array of rank {arg.type.ndim}, "
                        f"got rank {t.dim()}")
    n = lanes(arg.type)
    scalar = arg.type.dtype._wp_scalar_type_ if n > 1 else arg.type.dtype
    if wp.dtype_from_torch(t.dtype) != scalar:
        raise TypeError(f"kernel {kernel.key}: argument {arg.label} must hold {scalar.__name__}, got {t.dtype}")
    if n > 1 and (t.shape[-1] % n or (t.stride(-1) != 1 and t.shape[-1] > 1)):
        raise TypeError(f"kernel {kernel.key}: argument {arg.label} reads {n}-vectors from the last dimension, "
                        f"which must be contiguous and a multiple of {n}; got shape {tuple(t.shape)}, strides "
                        f"{t.stride()}")
    return n


# Recorded launches (``wp.launch(..., record_cmd=True)``), one per kernel, device, direction and block size,
# and per thread (a recorded launch holds its arguments, so two threads must never share one). The first
# launch of a kernel packs every argument through ``wp.launch``; later ones write the new tensors' pointers
# into the recorded array descriptors in place (and shapes and strides only where they changed), and scalars
# only where their value changed, which costs a fraction of packing them anew. A CUDA launch copies its
# parameters when it is queued, so the next call may overwrite them at once; the stream is passed per launch.
_recorded = threading.local()

_WARP_SCALARS = (wp.float16, wp.float32, wp.float64)


def _plain(x):
    """A scalar launch argument as its parameter holds it: Warp scalars as Python numbers."""
    return x.value if isinstance(x, _WARP_SCALARS) else x


_GRID = "grid"


class _Recorded:
    """A recorded launch and, per argument, what its parameter holds now: ``[param, rank, dtype, shape,
    stride]`` for an array (``param`` the descriptor the launch reads), ``[param, None, value]`` for a scalar,
    ``[None, _GRID, grid]`` for a grid struct of :func:`grid_arg`, ``None`` for any other value (packed through
    Warp each time). ``held`` (the caller's) keeps the compact
    copies of broadcast inputs alive until the launch is queued."""

    __slots__ = ("cmd", "dim", "tiled", "kernel", "fwd", "adj")

    def __init__(self, kernel, dim, inputs, adj_inputs, dev, adjoint, block_dim, held: list):
        args = _arguments(kernel, inputs, held)
        adj = _arguments(kernel, adj_inputs, held) if adjoint else []
        cmd = _wp_launch(kernel, dim, args, adj, dev, None, adjoint, block_dim, record=True)
        self.cmd, self.dim, self.tiled, self.kernel = cmd, dim, block_dim > 0, kernel
        n = len(kernel.adj.args)
        self.fwd = self._slots(1, inputs)
        self.adj = self._slots(1 + n, adj_inputs) if adjoint else None

    def _slots(self, base: int, values: list) -> list:
        cmd = self.cmd
        slots = []
        for i, x in enumerate(values):
            param = cmd.params[base + i]
            # the launch must read this very object (CUDA: through its address), or it cannot be written in place
            # (``params_addr`` is a ctypes array of void pointers: indexing it gives a Python int)
            in_place = not cmd.params_addr or cmd.params_addr[base + i] == ctypes.addressof(param)
            descriptor = _array_descriptor_type()
            if isinstance(x, torch.Tensor) and in_place and descriptor is not None and type(param) is descriptor:
                t = dense(x)
                slots.append([param, t.dim(), t.dtype, t.shape, t.stride()])
            elif isinstance(x, (int, float, *_WARP_SCALARS)) and in_place and not isinstance(param, ctypes.Structure):
                slots.append([param, None, _plain(x)])
            elif type(x) in _grid_types:
                slots.append([None, _GRID, x])
            else:
                slots.append(None)
        return slots

    def replay(self, dim, inputs, adj_inputs, held: list) -> None:
        if dim != self.dim:
            # a tiled launch's last dimension is the block size Warp resolved for the device (1 on the CPU
            # unless CPU blocks are enabled), which the recorded launch holds
            self.cmd.set_dim([dim, self.cmd.block_dim] if self.tiled else [dim])
            self.dim = dim
        self._fill(self.fwd, inputs, held, False)
        if self.adj is not None:
            self._fill(self.adj, adj_inputs, held, True)

    def _fill(self, slots, values, held, adjoint) -> None:
        kernel = self.kernel
        if values is None or len(values) != len(slots):
            got = "none" if values is None else len(values)
            raise TypeError(f"kernel {kernel.key} takes {len(slots)} arguments, got {got}")
        for i, x in enumerate(values):
            slot = slots[i]
            if slot is None:  # through Warp, packed anew
                if isinstance(x, torch.Tensor):
                    n = _check_array(kernel, kernel.adj.args[i], x)
                    self.cmd.set_param_at_index_from_ctype(i, _descriptor(x, held, n), adjoint=adjoint)
                else:
                    self.cmd.set_param_at_index(i, x, adjoint=adjoint)
                continue
            param = slot[0]
            if slot[1] is _GRID:  # packed anew only when it is another grid (grid_arg's are never changed)
                if x is not slot[2]:
                    self.cmd.set_param_at_index(i, x, adjoint=adjoint)
                    slot[2] = x
                continue
            if slot[1] is None:  # a scalar
                v = _plain(x)
                if v != slot[2]:
                    param.__init__(v)
                    slot[2] = v
                continue
            if not isinstance(x, torch.Tensor):
                raise TypeError(f"kernel {kernel.key}: argument {kernel.adj.args[i].label} takes a tensor, got "
                                f"{type(x).__name__}")
            stride = x.stride()
            if 0 in stride and x.numel() > 0:
                x = x.contiguous()
                held.append(x)
                stride = x.stride()
            shape = x.shape
            if shape != slot[3] or stride != slot[4] or x.dtype is not slot[2]:
                array_shape, strides = _layout(x, _check_array(kernel, kernel.adj.args[i], x))
                for d in range(x.dim()):
                    param.shape[d] = array_shape[d]
                    param.strides[d] = strides[d]
                slot[2], slot[3], slot[4] = x.dtype, shape, stride
            param.data = _data_ptr(x)


def _recorded_launch(kernel, dim, inputs, adj_inputs, dev, stream, adjoint, block_dim) -> None:
    table = getattr(_recorded, "table", None)
    if table is None:
        table = _recorded.table = {}
    # on the CPU the block size a tiled launch gets depends on wp.config.enable_cpu_blocks at launch time
    key = (kernel, dev.alias, adjoint, block_dim, dev.is_cpu and bool(wp.config.enable_cpu_blocks))
    entry = table.get(key)
    held: list = []  # compact copies of broadcast tensors, alive until the launch is queued
    if entry is None:
        if dev.is_cpu:
            with _wp_launch_lock:
                entry = _Recorded(kernel, dim, inputs, adj_inputs, dev, adjoint, block_dim, held)
        else:
            entry = _Recorded(kernel, dim, inputs, adj_inputs, dev, adjoint, block_dim, held)
        table[key] = entry
    else:
        entry.replay(dim, inputs, adj_inputs, held)
    entry.cmd.launch(stream)


# How each device launches: recorded launches on both (``_direct_launch`` is kept for the tests and benchmarks
# that compare the two ways)
_cpu_launch = _recorded_launch
_cuda_launch = _recorded_launch


# the kernel modules each device's default paths launch: the CPU's (the splat's gathering forward among them: it
# runs on a CPU of several threads), and on CUDA also the sampling's gathered feature gradient (the CPU scatters
# it), the sparse conv's GEMM tiles and row products, and the deformable convolution's channels-last path; and the
# sampling's vector backward, which a plan's variant picks (``SamplePlan.vector_backward``)
_CPU_MODULES = ("splat.covariance_kernels", "splat.support_kernels", "splat.weight_kernels", "splat.scatter_kernels",
                "splat.gather_kernels", "splat.backward_kernels", "splat.finish_kernels", "splat.query_kernels",
                "sampling.kernels", "sampling.projection_kernels", "sampling.backward_kernels",
                "sampling.order_kernels", "sparse_conv.kernels", "sparse_conv.table_kernels", "render.kernels",
                "deform_conv.kernels", "frames.kernels")
KERNEL_MODULES = {
    "cpu": _CPU_MODULES,
    "cuda": _CPU_MODULES + ("sampling.feature_grad_kernels", "sparse_conv.gemm_kernels",
                            "sparse_conv.pair_rows_kernels", "deform_conv.channels_last_kernels",
                            "deform_conv.geometry_kernels", "deform_conv.tap_grad_kernels",
                            "sampling.vector_backward_kernels"),
}


def compile_kernels(device="cpu", progress=None) -> float:
    """Compile (or load from Warp's kernel cache) every kernel module the ops use on ``device`` by default,
    so that no first call pays for it (a module launched tiled is built for the block size it declares as
    ``LAUNCH_BLOCK_DIM``); returns the seconds it took. Warp compiles a module once per
    machine, Warp version and module source, into its kernel cache (``wp.config.kernel_cache_dir``), and
    later processes load it from there. ``progress(name)`` is called before each module."""
    import importlib
    import time

    ensure_init()
    dev = wp.get_device(str(device))
    start = time.time()
    for name in KERNEL_MODULES["cuda" if dev.is_cuda else "cpu"]:
        if progress is not None:
            progress(name)
        module = importlib.import_module(f"{__package__}.{name}")
        wp.load_module(module, device=dev, block_dim=getattr(module, "LAUNCH_BLOCK_DIM", None))
    return time.time() - start


def kernel_cache_dir() -> str:
    """Where Warp keeps its compiled kernels for this process."""
    ensure_init()
    return str(wp.config.kernel_cache_dir)
