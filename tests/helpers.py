"""Random Gaussians, multi-view sampling inputs and comparison helpers shared by the kernel tests."""

import importlib
import os
import sys

import torch

from stgs_kernels import GridSpec
from stgs_kernels.testing import random_levels, random_points, surround_lidar2img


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


# multi-view sampling inputs (tests/test_sampling*.py)
IMG = (32, 48)
SHAPES = [(8, 12), (4, 6), (3, 3)]


def make_inputs(B, Q, P, N, C, G, device, shapes=SHAPES, dtype=torch.float32, seed=None, extent=20.0):
    """(levels [B, N, C, H_l, W_l] each, points [B, Q, P, 3], lidar2img [B, N, 4, 4], weights [B, Q, P, N, L, G])
    on ``device`` in ``dtype``, all but the cameras requiring grad: surround cameras of an ``IMG`` image, points
    within ``extent`` metres (some behind or beside every camera)."""
    gen = torch.Generator().manual_seed(seed) if seed is not None else None
    cams = surround_lidar2img(B, N, IMG, jitter=0.3, generator=gen)
    pts = random_points(B, Q, P, extent=extent, generator=gen)
    levels = random_levels(B, N, C, shapes, generator=gen)
    w = torch.rand(B, Q, P, N, len(shapes), G, generator=gen, dtype=torch.float64)
    move = dict(device=device, dtype=dtype)
    return ([t.to(**move).requires_grad_() for t in levels], pts.to(**move).requires_grad_(), cams.to(**move),
            w.to(**move).requires_grad_())


def as_double_cpu(levels, pts, cams, w):
    """The inputs of :func:`make_inputs` as float64 CPU copies (fresh leaves), for the reference."""
    return [t.detach().double().cpu().requires_grad_() for t in levels], pts.detach().double().cpu().requires_grad_(), \
        cams.double().cpu(), w.detach().double().cpu().requires_grad_()
