"""A process forked while another thread is inside an op runs the ops in the child: the locks that serialise CPU
launches and the CPU pool are made anew there (a lock held by a thread the child does not inherit would stay held
for good)."""

import multiprocessing
import threading

import pytest
import torch

from stgs_kernels import GridSpec, _cpu_split, _warp, splat_gaussians

GRID = GridSpec.from_pc_range([-2, -2, -2, 2, 2, 2], 0.5)


def _splat(grad: bool = False) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    m = torch.rand(1, 40, 3, generator=gen) * 3 - 1.5
    s = torch.rand(1, 40, 3, generator=gen) * 0.3 + 0.2
    r, o = torch.randn(1, 40, 4, generator=gen), torch.rand(1, 40, generator=gen)
    f = torch.randn(1, 40, 5, generator=gen)
    f.requires_grad_(grad)
    out = splat_gaussians(m, s, r, o, f, GRID, mode="probabilistic")
    if grad:
        out[1].sum().backward()
        return f.grad
    return out[1]


def _child(queue) -> None:
    torch.set_num_threads(2)  # a split launch: the pool too
    queue.put(float(_splat(grad=True).abs().sum()))


@pytest.mark.skipif(not hasattr(__import__("os"), "register_at_fork"), reason="no fork on this platform")
def test_fork_while_another_thread_holds_the_launch_locks():
    want = float(_splat(grad=True).abs().sum())  # every lock the ops take now exists
    locks = [*_warp._module_locks.values(), _warp._wp_launch_lock, _cpu_split._pool_lock]
    held, release = threading.Event(), threading.Event()

    def hold():
        for lock in locks:
            lock.acquire()
        held.set()
        release.wait()
        for lock in reversed(locks):
            lock.release()

    holder = threading.Thread(target=hold, daemon=True)
    holder.start()
    assert held.wait(30)
    try:
        ctx = multiprocessing.get_context("fork")
        queue = ctx.Queue()
        child = ctx.Process(target=_child, args=(queue,))
        child.start()
        child.join(60)
        if child.is_alive():
            child.kill()
            pytest.fail("the forked child hung on a lock it inherited")
        assert child.exitcode == 0
        assert queue.get(timeout=10) == pytest.approx(want, rel=1e-6)
    finally:
        release.set()
        holder.join(30)
