"""Random Gaussians and comparison helpers shared by the kernel tests."""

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


def capture_cuda_graph(fn, warmup=3):
    """``fn()`` (CUDA work only, no host syncs) captured as one CUDA graph after ``warmup`` eager calls on a side
    stream (kernels loaded, allocator settled), torch's recipe. Returns ``(replay, outputs)``: ``replay()``
    reruns every captured kernel on the tensors the capture saw (refill inputs in place), and ``outputs`` is
    what the captured call returned, overwritten by each replay."""
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for _ in range(warmup):
            fn()
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        outputs = fn()
    return graph.replay, outputs
