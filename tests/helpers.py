"""Random Gaussians and comparison helpers shared by the kernel tests."""

import importlib
import os
import sys

import torch

from stgs_kernels import GridSpec


def random_gaussians(B, K, C, grid: GridSpec, device, dtype=torch.float32, scale=(0.1, 0.7), margin=1.0, seed=None):
    """Means spread over the grid and ``margin`` metres beyond it (so some boxes are clipped)."""
    gen = torch.Generator().manual_seed(seed) if seed is not None else None
    lo = torch.tensor(grid.origin, dtype=torch.float64) - margin
    hi = torch.tensor(grid.pc_range[3:], dtype=torch.float64) + margin
    m = torch.rand(B, K, 3, generator=gen, dtype=torch.float64) * (hi - lo) + lo
    s = torch.rand(B, K, 3, generator=gen, dtype=torch.float64) * (scale[1] - scale[0]) + scale[0]
    r = torch.randn(B, K, 4, generator=gen, dtype=torch.float64)
    a = torch.rand(B, K, generator=gen, dtype=torch.float64)
    f = torch.randn(B, K, C, generator=gen, dtype=torch.float64)
    return [t.to(device=device, dtype=dtype).requires_grad_() for t in (m, s, r, a, f)]


def as_tuple(x):
    return x if isinstance(x, tuple) else (x,)


def assert_close(actual, expected, rtol, atol, what=""):
    actual, expected = as_tuple(actual), as_tuple(expected)
    assert len(actual) == len(expected)
    for i, (a, e) in enumerate(zip(actual, expected)):
        assert a.shape == e.shape, f"{what}[{i}]: shape {tuple(a.shape)} vs {tuple(e.shape)}"
        assert torch.isfinite(a).all(), f"{what}[{i}]: non-finite values"
        torch.testing.assert_close(a.detach().cpu().to(e.dtype), e.detach().cpu(), rtol=rtol, atol=atol,
                                   msg=lambda m: f"{what}[{i}]: {m}")


def weighted_sum(outputs, seed=0):
    """A scalar that depends on every output element with random weights."""
    gen = torch.Generator().manual_seed(seed)
    total = 0.0
    for o in as_tuple(outputs):
        w = torch.randn(o.shape, generator=gen, dtype=torch.float64).to(device=o.device, dtype=o.dtype)
        total = total + (o * w).sum()
    return total


BENCHMARKS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks")


def load_benchmark(name: str):
    """The benchmark script ``benchmarks/<name>.py`` imported as a module, for the tests of the scripts
    themselves. A script imports its siblings (``common``) from its own folder, which Python puts first on
    ``sys.path`` when the script is run; the folder is put there the same way here, once."""
    folder = os.path.normpath(BENCHMARKS)
    if folder not in sys.path:
        sys.path.insert(0, folder)
    return importlib.import_module(name)


def assert_runs_agree(actual, expected, device, rtol, atol, what="", rel_norm=1e-4):
    """Two runs of the same float32 computation: elementwise within ``rtol`` / ``atol`` on the CPU, where the
    kernels are deterministic; on CUDA each tensor within ``rel_norm`` of the other's norm instead, because float
    atomics add in a different order from run to run, and a few elements whose gradient is a sum of many
    cancelling terms (the probabilistic mode's cube support) come out further apart than a tight elementwise
    tolerance allows. A wrong result is off by far more than either bound."""
    if torch.device(device).type != "cuda":
        assert_close(actual, expected, rtol, atol, what)
        return
    actual, expected = as_tuple(actual), as_tuple(expected)
    assert len(actual) == len(expected)
    for i, (a, e) in enumerate(zip(actual, expected)):
        assert a.shape == e.shape, f"{what}[{i}]: shape {tuple(a.shape)} vs {tuple(e.shape)}"
        assert torch.isfinite(a).all(), f"{what}[{i}]: non-finite values"
        a, e = a.detach().double().cpu(), e.detach().double().cpu()
        gap = (a - e).norm().item()
        assert gap <= rel_norm * e.norm().item() + atol, f"{what}[{i}]: |a - b| = {gap:.3e}, |b| = {e.norm():.3e}"
