"""Timing, memory and reporting shared by the benchmark scripts."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time

import torch


def run_arguments(p, cuda_repeats: int = 20, cpu_repeats: int = 2, small: str = "small sizes (a smoke run)"):
    """Adds the options every timing script of one workload takes to the parser ``p``: ``--device``,
    ``--repeats``, ``--small`` and ``--json``."""
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--repeats", type=int, default=None,
                   help=f"timed runs (default {cuda_repeats} on CUDA, {cpu_repeats} on the CPU)")
    p.add_argument("--small", action="store_true", help=small)
    p.add_argument("--json", default=None)
    p.set_defaults(cuda_repeats=cuda_repeats, cpu_repeats=cpu_repeats)


def repeats_of(args, device) -> int:
    """The timed runs of a parse of :func:`run_arguments`' options on ``device``."""
    return args.repeats or (args.cuda_repeats if device.type == "cuda" else args.cpu_repeats)


def backward_thread_argument(p, who: str = "every backward") -> None:
    """Adds ``--backward-on-caller`` to the parser ``p``: the timed calls run ``who`` on the thread that calls it
    (``torch.autograd.set_multithreading_enabled(False)``) instead of on autograd's CUDA device thread."""
    p.add_argument("--backward-on-caller", action="store_true",
                   help=f"run {who} on the thread that calls it (torch.autograd.set_multithreading_enabled(False)), "
                        "not on autograd's CUDA device thread")


def backward_thread(args):
    """The context a parse of :func:`backward_thread_argument` times under: autograd's multithreading off with
    ``--backward-on-caller``, else on. Thread-local, and set back on exit, so an in-process caller keeps its own;
    like torch's own, it takes effect when made, so use it only as ``with backward_thread(args):``."""
    return torch.autograd.set_multithreading_enabled(not args.backward_on_caller)


def with_graphed_ops(fn, max_instances: int = 2):
    """``fn`` with every op of this library inside it replayed as a CUDA graph (``stgs_kernels.cuda_graphs``)."""
    from stgs_kernels import cuda_graphs

    def call(*args, **kwargs):
        with cuda_graphs(max_instances=max_instances):
            return fn(*args, **kwargs)
    return call


def plan_fields(cls, items) -> dict:
    """Fields of the plan dataclass ``cls`` from ``FIELD=INT`` strings (bool fields as 0 / 1), for a plan override;
    ``ValueError`` naming the fields where one is unknown or not an integer."""
    import dataclasses

    types = {f.name: f.type for f in dataclasses.fields(cls)}
    fields = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in types or not value.lstrip("-").isdigit():
            raise ValueError(f"{cls.__name__} fields are given as FIELD=INT with FIELD one of {sorted(types)}, "
                             f"got {item!r}")
        fields[key] = bool(int(value)) if types[key] in ("bool", bool) else int(value)
    return fields


# ops that touch host values: a tensor made from host numbers, a value read back, an output sized by values
# (boolean indexing and the like); on CUDA those whose tensors live on the GPU wait for it
_HOST_VALUE_OPS = {"aten.lift_fresh": "host numbers to a tensor", "aten._local_scalar_dense": "value read back",
                   "aten.equal": "value read back",
                   # the error check of torch.linalg's solve, inv, cholesky, ... (their _ex forms have none)
                   "aten._linalg_check_errors": "value read back (linalg error check)",
                   "aten.nonzero": "size read back", "aten.masked_select": "size read back",
                   "aten.unique": "size read back", "aten._unique2": "size read back",
                   "aten.bincount": "size read back", "aten.argwhere": "size read back"}


def count_ops(fn, packages=("stgs", "stgs_kernels")) -> dict:
    """Run ``fn()`` once, counting the ops it dispatches to torch's kernels (the host's work per op on a GPU):
    ``{"ops": n, "by_file": {file: n}, "host_values": {"what at file:line (function)": n}}``, each op put at the
    first frame of its Python stack inside ``packages``, else at ``(outside the packages)``: there go the ops of a
    backward that a script calls, run by autograd's engine (those of this library's backward formulas run
    Python code inside it). ``host_values`` counts the ops that touch host values (``_HOST_VALUE_OPS``, boolean
    indexing, copies between the host and a GPU); those marked ``[GPU]`` ran on GPU tensors, and each waited for
    the GPU to finish its queued work."""
    from collections import Counter

    from torch.utils._python_dispatch import TorchDispatchMode

    roots = tuple(os.sep + name + os.sep for name in packages)

    def site():
        frame = sys._getframe(2)
        while frame is not None:
            path = frame.f_code.co_filename
            for root in roots:
                if root in path:
                    rel = root[1:] + path.rsplit(root, 1)[1]
                    return rel, f"{rel}:{frame.f_lineno} ({frame.f_code.co_name})"
            frame = frame.f_back
        return "(outside the packages)", "(outside the packages)"

    def on_gpu(values):
        return any(isinstance(v, torch.Tensor) and v.is_cuda for v in values)

    class Count(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.by_file, self.host_values = Counter(), Counter()

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            name = str(func.overloadpacket)
            file, line = site()
            self.by_file[file] += 1
            out = func(*args, **kwargs)
            what, gpu = _HOST_VALUE_OPS.get(name), on_gpu(args)
            if what is None and name == "aten.repeat_interleave" and "Tensor" in str(func) and kwargs.get(
                    "output_size") is None:
                what = "size read back"  # repeats given as a tensor, the output's size not
            if what is None and name in ("aten.index", "aten.index_put", "aten.index_put_") and any(
                    isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] or ())):
                what = "boolean index (size read back)"
            if what is None and name in ("aten._to_copy", "aten.copy_") and not gpu and on_gpu([out]):
                what, gpu = "host to GPU copy", True
            if what is None and name == "aten._to_copy" and gpu and not on_gpu([out]):
                what = "GPU to host copy"  # .cpu(), .tolist(), .to("cpu"): a wait for the GPU
            if what is not None:
                self.host_values[("[GPU] " if gpu else "") + f"{what} at {line}"] += 1
            return out

    counter = Count()
    with counter:
        fn()
    return {"ops": sum(counter.by_file.values()), "by_file": dict(counter.by_file.most_common()),
            "host_values": dict(counter.host_values.most_common())}


def print_op_counts(name: str, counts: dict, files: int = 12) -> None:
    """Print a :func:`count_ops` result: the total, the ``files`` busiest files and every op on host values."""
    waits = sum(n for line, n in counts["host_values"].items() if line.startswith("[GPU]"))
    print(f"\n== {name}: {counts['ops']} ops dispatched; {sum(counts['host_values'].values())} on host values, "
          f"{waits} of them waiting for a GPU")
    for file, n in list(counts["by_file"].items())[:files]:
        print(f"  {n:7d}  {file}")
    for line, n in counts["host_values"].items():
        print(f"  {n:7d}  {line}")


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def kernel_ms(prof, calls: int) -> float:
    """GPU kernel time per call of a ``torch.profiler`` run over ``calls`` calls, from device-side events only.
    (Custom ops' CPU-side events also carry the device time of the kernels they launch; adding those would
    count every kernel twice.)"""
    from torch.autograd import DeviceType

    return sum(e.self_device_time_total for e in prof.key_averages()
               if e.device_type == DeviceType.CUDA and not getattr(e, "is_user_annotation", False)) / calls / 1e3


def host_ms(fn, device, calls: int) -> float:
    """The host's ms per call to issue ``calls`` calls of ``fn`` back to back (no synchronisation between them: what
    a call costs the calling thread when the GPU keeps up); synchronised before and after."""
    sync(device)
    t0 = time.perf_counter()
    for _ in range(calls):
        fn()
    host = (time.perf_counter() - t0) / calls * 1e3
    sync(device)
    return host


def host_and_kernel_ms(fn, device, calls: int = 20) -> dict:
    """``{"host_ms", "kernel_ms"}`` per call of ``fn``: :func:`host_ms`, and on CUDA the GPU kernel time per call
    (:func:`kernel_ms`; None on the CPU, where the kernels run on the host)."""
    fn()
    host = host_ms(fn, device, calls)
    kernels = None
    if device.type == "cuda":
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            for _ in range(calls):
                fn()
            sync(device)
        kernels = kernel_ms(prof, calls)
    return {"host_ms": host, "kernel_ms": kernels}


def timed(fn, device, repeats, warmup):
    """Median and all run times (ms) of ``fn``: CUDA events on the GPU, wall time on the CPU."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize(device)
            times.append(start.elapsed_time(end))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), times


def peak_extra_mb(fn, device):
    """Peak CUDA memory allocated by one call of ``fn`` above what was allocated before (None on CPU)."""
    if device.type != "cuda":
        return None
    sync(device)
    torch.cuda.reset_peak_memory_stats(device)
    base = torch.cuda.memory_allocated(device)
    fn()
    sync(device)
    return (torch.cuda.max_memory_allocated(device) - base) / 2**20


def measure(fwd, fwd_bwd, device, repeats, warmup) -> dict:
    """Forward and forward+backward medians (ms), every run, and peak extra memory (MB, CUDA)."""
    f_ms, f_all = timed(fwd, device, repeats, warmup)
    fb_ms, fb_all = timed(fwd_bwd, device, repeats, warmup)
    return {"forward_ms": f_ms, "forward_backward_ms": fb_ms, "forward_all_ms": f_all,
            "forward_backward_all_ms": fb_all, "forward_peak_extra_mb": peak_extra_mb(fwd, device),
            "forward_backward_peak_extra_mb": peak_extra_mb(fwd_bwd, device)}


def measure_graphed(fwd, fwd_bwd, device, repeats, warmup) -> dict:
    """:func:`measure` of CUDA-graph replays of ``fwd`` and ``fwd_bwd`` (each captured once, see
    ``tests/helpers.capture_cuda_graph``): the op's GPU time without the host's launch overhead, what a model
    captured whole (``torch.cuda.graphs``) sees. Memory is not reported: a graph holds its pool throughout."""
    from stgs_kernels.testing import capture_cuda_graph

    row = measure(capture_cuda_graph(fwd)[0], capture_cuda_graph(fwd_bwd)[0], device, repeats, warmup)
    row["forward_peak_extra_mb"] = row["forward_backward_peak_extra_mb"] = None
    return row


def device_name(device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return (f"{platform.processor() or platform.machine()} ({torch.get_num_threads()} torch threads, which the "
            "Warp kernels split across cores use too)")


def print_table(rows, label="impl", width=22) -> None:
    """rows: (label, result of :func:`measure`) pairs."""

    def fmt(x):
        return "-" if x is None else f"{x:.2f}"

    print(f"{label:<{width}}{'fwd ms':>10}{'fwd+bwd ms':>12}{'fwd MB':>10}{'fwd+bwd MB':>12}")
    for name, r in rows:
        print(f"{name:<{width}}{fmt(r['forward_ms']):>10}{fmt(r['forward_backward_ms']):>12}"
              f"{fmt(r['forward_peak_extra_mb']):>10}{fmt(r['forward_backward_peak_extra_mb']):>12}")


def _tree_commit():
    """The commit of this checkout (with ``+`` where the tree has uncommitted changes), or None."""
    import subprocess

    here = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True,
                                text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return commit + ("+" if dirty else "") if commit else None
    except (OSError, subprocess.SubprocessError):
        return None  # not a git checkout (the GPU machine's copy may be one; a packed tree is not)


# read when the process starts, so that a long run's file names the tree it ran, not one committed during it
_START_COMMIT = _tree_commit()


def provenance() -> dict:
    """The command line, the commit the process started from (with ``+`` where the tree had uncommitted changes)
    and warp's version: what the tables generated from a result file (``docs/tables.py``) cite beside its
    figures."""
    import warp

    commit = os.environ.get("STGS_COMMIT", _START_COMMIT)  # a copy of the tree without .git names its commit so
    argv = [os.path.basename(sys.argv[0]), *sys.argv[1:]]
    return {"command": " ".join(argv), "commit": commit, "warp": warp.config.version}


def write_json(path, results) -> None:
    """Write ``results`` with :func:`provenance`'s keys added (those already there are kept)."""
    if path:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as fh:
            json.dump({**provenance(), **results}, fh, indent=1)
