"""Warp runtime glue shared by every kernel family: init, devices, streams, launches.

Kernel modules never import torch; op modules never touch Warp except through these helpers.
"""

from __future__ import annotations

import functools
import os
import threading
from typing import Optional

import torch
import warp as wp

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
        wp.init()
        _ready = True


def device_of(t: torch.Tensor):
    ensure_init()
    return wp.device_from_torch(t.device)


def dense(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself, or a compact copy when it has broadcast (zero) strides, as autograd's gradients may."""
    if t.numel() > 0 and 0 in t.stride():
        return t.contiguous()
    return t


def scalar(dtype: torch.dtype, value: float):
    """A Warp scalar of the kernel precision matching ``dtype``."""
    return wp.float64(value) if dtype == torch.float64 else wp.float32(value)


_HALF = {torch.float16: wp.float16, torch.bfloat16: wp.bfloat16}
HALF_DTYPES = tuple(_HALF)  # torch dtypes that kernels registered with ``half_storage`` read as stored


def concrete_kernel(kernel, dtype: torch.dtype, storage: Optional[torch.dtype] = None):
    """The float32 or float64 instance (matching ``dtype``) of a generic kernel; with ``storage`` float16 or
    bfloat16 (and ``dtype`` float32), the instance that reads those inputs in half precision."""
    scalar = wp.float64 if dtype == torch.float64 else wp.float32
    if storage in _HALF and scalar == wp.float32:
        return concrete(kernel, (scalar, _HALF[storage]))
    return concrete(kernel, scalar)


def grid_stride_threads(t: torch.Tensor) -> int:
    """How many threads a grid-stride launch uses: enough to fill a GPU, one on the (serial) CPU."""
    dev = device_of(t)
    if dev.is_cpu:
        return 1
    return int(dev.sm_count) * 1024


def _descriptor(x, held: list):
    """A torch tensor -> zero-copy Warp array descriptor (broadcast tensors compacted first); anything else
    as it is. ``held`` keeps every tensor alive until the launch is queued (descriptors do not)."""
    if not isinstance(x, torch.Tensor):
        return x
    t = dense(x)
    held.append(t)
    make = _array_descriptor_type()
    if make is None:
        return wp.from_torch(t, requires_grad=False, return_ctype=True)
    size = t.element_size()
    return make(t.data_ptr(), 0, t.dim(), t.shape, [s * size for s in t.stride()])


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
           block_dim: int = 0) -> None:
    """Launch a concrete ``kernel`` on ``like``'s device, on torch's current stream for CUDA tensors.

    ``inputs`` (and ``adj_inputs``) mix torch tensors, passed zero-copy as array descriptors, and scalars.
    Outputs must be tensors allocated by the caller (never broadcast views). ``block_dim`` > 0 launches the
    kernel tiled: ``dim`` blocks of ``block_dim`` threads, ``wp.tid()`` = (block, lane); on the CPU a block is
    one thread unless ``wp.config.enable_cpu_blocks`` is set (the kernel must read ``wp.block_dim()``)."""
    dev = device_of(like)
    if dim <= 0:
        return
    held: list = []
    args = [_descriptor(x, held) for x in inputs]
    adj = [_descriptor(x, held) for x in adj_inputs] if adj_inputs is not None else []
    if dev.is_cuda:
        _recorded_launch(kernel, dim, args, dev, wp.stream_from_torch(like.device), adjoint, adj, block_dim)
    else:
        with _cpu_lock(kernel.module):
            _recorded_launch(kernel, dim, args, dev, None, adjoint, adj, block_dim)


def _direct_launch(kernel, dim, args, dev, stream, adjoint, adj, block_dim) -> None:
    """One ``wp.launch`` (or ``wp.launch_tiled``), every argument packed and checked; the recorded launches below
    replace it (``benchmarks/peers.py --direct-launches`` swaps it back in to compare the two)."""
    if block_dim > 0:
        wp.launch_tiled(kernel, dim=[dim], block_dim=block_dim, inputs=args, device=dev, stream=stream,
                        adjoint=adjoint, adj_inputs=adj)
    else:
        wp.launch(kernel, dim=dim, inputs=args, device=dev, stream=stream, adjoint=adjoint, adj_inputs=adj)


# Recorded launches (``wp.launch(..., record_cmd=True)``), one per kernel, device, direction and block size,
# and per thread (a recorded launch holds its arguments, so two threads must never share one). The first
# launch of a kernel goes through ``wp.launch``, which checks every argument against the kernel's signature;
# later ones only swap the arguments in (``set_param_at_index_from_ctype``), which costs a fraction of
# ``wp.launch``'s per-argument packing, and check the array ranks. A CUDA launch copies its parameters when it
# is queued, so the next call may overwrite the recorded ones at once; the stream is passed per launch.
_recorded = threading.local()


def _plain(x):
    """A launch argument as ``set_param_at_index_from_ctype`` takes it: array descriptors as they are, Warp
    scalars as Python numbers."""
    return x.value if isinstance(x, (wp.float32, wp.float64, wp.float16)) else x


def _ranks(kernel) -> list:
    """Each argument's array rank (None for a scalar), to check the descriptors of a replayed launch."""
    return [getattr(a.type, "ndim", None) if wp.types.is_array(a.type) else None for a in kernel.adj.args]


def _set_args(cmd, ranks, args, adjoint_half: bool, kernel) -> None:
    if len(args) != len(ranks):
        raise TypeError(f"kernel {kernel.key} takes {len(ranks)} arguments, got {len(args)}")
    for i, (x, rank) in enumerate(zip(args, ranks)):
        if rank is not None and getattr(x, "ndim", rank) != rank:
            raise TypeError(f"kernel {kernel.key}: argument {kernel.adj.args[i].label} must be an array of rank "
                            f"{rank}, got rank {x.ndim}")
        cmd.set_param_at_index_from_ctype(i, _plain(x), adjoint=adjoint_half)


def _recorded_launch(kernel, dim, args, dev, stream, adjoint, adj, block_dim) -> None:
    table = getattr(_recorded, "table", None)
    if table is None:
        table = _recorded.table = {}
    # on the CPU the block size a tiled launch gets depends on wp.config.enable_cpu_blocks at launch time
    key = (id(kernel), dev.alias, adjoint, block_dim, bool(wp.config.enable_cpu_blocks) and dev.is_cpu)
    entry = table.get(key)
    if entry is None:
        if block_dim > 0:
            cmd = wp.launch_tiled(kernel, dim=[dim], block_dim=block_dim, inputs=args, device=dev, stream=stream,
                                  adjoint=adjoint, adj_inputs=adj, record_cmd=True)
        else:
            cmd = wp.launch(kernel, dim=dim, inputs=args, device=dev, stream=stream, adjoint=adjoint,
                            adj_inputs=adj, record_cmd=True)
        table[key] = entry = [cmd, dim, _ranks(kernel), kernel]  # the kernel kept alive with its id
    else:
        cmd, last, ranks, _ = entry
        if dim != last:
            # a tiled launch's last dimension is the block size Warp resolved for the device (1 on the CPU
            # unless CPU blocks are enabled), which the recorded launch holds
            dims = [dim, cmd.block_dim] if block_dim > 0 else [dim]
            cmd.set_dim(dims)
            entry[1] = dim
        _set_args(cmd, ranks, args, False, kernel)
        if adjoint:
            _set_args(cmd, ranks, adj, True, kernel)
    entry[0].launch(stream)


# the kernel modules each device's default paths launch (the sparse conv's GEMM tiles only run on CUDA; on
# the CPU the feature gradient of the sampling is scattered, so its gather module is CUDA-only too)
KERNEL_MODULES = {
    "cpu": ("splat.kernels", "sampling.kernels", "sampling.backward_kernels", "sparse_conv.kernels",
            "render.kernels"),
    "cuda": ("splat.kernels", "sampling.kernels", "sampling.backward_kernels", "sampling.feature_grad_kernels",
             "sparse_conv.kernels", "sparse_conv.gemm_kernels", "render.kernels"),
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
