"""CPU launches cut into ranges of threads that run at once on several cores.

Warp's CPU backend runs the threads of one launch one after another, on one core. A kernel whose thread ``i`` is
``wp.tid() + first`` (``first`` one of its arguments) can instead be launched once per contiguous range of its
threads, each launch from a thread of a pool: Warp's CPU launches release the GIL while the kernel runs, so the
ranges run on as many cores. This module cuts the ranges and runs them; ``_warp.launch(..., split="first")``
decides what each range's launch gets.
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from typing import Callable

import torch

# a launch of fewer threads than this per core runs in one range: a range's launch (packing, a pool hand-off)
# costs more than a few threads' work
MIN_THREADS_PER_RANGE = 16
# the most memory the zeroed copies of a split launch's summed outputs may take (fewer ranges where they would
# take more: the sampling backward's feature gradient at nuScenes size, 6 x 30,800 pixels x 128 float32 channels,
# is 95 MB a copy)
COPY_BUDGET_BYTES = 512 << 20


def _assume_constant_result(fn: Callable) -> Callable:
    """``torch.compiler.assume_constant_result`` without its import cost: that decorator imports ``torch._dynamo``
    (slow to import, and needed only once a user compiles) just to set this flag, which ``torch.compile`` reads
    when it meets the function (``tests/test_cpu_split.py`` checks that it sets nothing else)."""
    fn._dynamo_marked_constant = True
    return fn


@_assume_constant_result
def cpu_threads() -> int:
    """How many cores a split CPU launch may use: torch's intra-op thread count (``torch.set_num_threads``,
    ``OMP_NUM_THREADS``), so that one setting governs torch's CPU operators and these kernels alike. Under
    ``torch.compile`` a choice made from it (the splat's ``algorithm="auto"``) is the count at tracing time."""
    return max(1, int(torch.get_num_threads()))


def ranges(dim: int, parts: int) -> list[tuple[int, int]]:
    """``dim`` threads cut into ``parts`` contiguous ranges (first, count) of sizes differing by at most one."""
    parts = max(1, min(parts, dim))
    base, extra = divmod(dim, parts)
    out, first = [], 0
    for k in range(parts):
        count = base + (1 if k < extra else 0)
        out.append((first, count))
        first += count
    return out


def parts_for(dim: int, copy_bytes: int = 0) -> int:
    """How many ranges a launch of ``dim`` threads is cut into: one per core, none shorter than
    :data:`MIN_THREADS_PER_RANGE` threads (but a launch of at most one thread per core, as a grid-stride kernel's,
    gets a range per thread), and no more than :data:`COPY_BUDGET_BYTES` allows where every range but the first
    takes ``copy_bytes`` of copies."""
    cores = cpu_threads()
    if copy_bytes > 0:
        cores = max(1, min(cores, 1 + COPY_BUDGET_BYTES // copy_bytes))
    if dim <= cores:
        return dim
    return max(1, min(cores, dim // MIN_THREADS_PER_RANGE))


_pool = None
_pool_key = None
_pool_lock = threading.Lock()


def _new_pool_after_fork() -> None:
    """In a forked child: a fresh lock and no pool (the child inherits neither the pool's threads nor, if another
    thread held it, a usable lock)."""
    global _pool, _pool_key, _pool_lock
    _pool, _pool_key, _pool_lock = None, None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_new_pool_after_fork)


def _executor(workers: int) -> concurrent.futures.ThreadPoolExecutor:
    """The pool of ``workers`` threads (made anew when the count changes, or in a forked child, which inherits
    the object but not its threads). A pool replaced is not shut down: another thread may be about to submit to
    it; its idle threads cost nothing."""
    global _pool, _pool_key
    key = (workers, os.getpid())
    with _pool_lock:
        if _pool_key != key:
            _pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="stgs-cpu")
            _pool_key = key
        return _pool


def run(parts: list[tuple[int, int]], run_range: Callable[[int, int, int], None]) -> None:
    """``run_range(k, first, count)`` for every range k of ``parts``: range 0 in the calling thread, the others in
    the pool at the same time. Returns when all have finished; the first error raised is raised here (after
    every range has finished, so that no range still writes to the outputs)."""
    if len(parts) == 1:
        run_range(0, *parts[0])
        return
    pool = _executor(len(parts) - 1)
    futures = [pool.submit(run_range, k, first, count) for k, (first, count) in enumerate(parts) if k > 0]
    error = None
    try:
        run_range(0, *parts[0])
    except BaseException as e:  # wait for the others before handing it on
        error = e
    for f in futures:
        try:
            f.result()
        except BaseException as e:
            error = error or e
    if error is not None:
        raise error
