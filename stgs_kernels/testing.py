"""Synthetic inputs and a CUDA-graph helper for tests and benchmarks of these ops (users' own tests may use them
too): surround camera rigs, random 3D points and feature levels, and the capture of a function as a CUDA graph."""

from __future__ import annotations

import contextlib
import math

import torch

__all__ = ["surround_lidar2img", "random_points", "random_levels", "capture_cuda_graph", "cpu_graph_replay"]


def surround_lidar2img(B, N, image_size, fov_deg=70.0, height=1.5, jitter=0.0, generator=None, dtype=torch.float64):
    """``[B, N, 4, 4]`` lidar2img of N cameras on a ring looking outwards (x right, y down, z forward)."""
    H, W = image_size
    f = 0.5 * W / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=dtype)
    mats = torch.empty(B, N, 4, 4, dtype=dtype)
    for b in range(B):
        for n in range(N):
            yaw = 2 * math.pi * n / N
            if jitter:
                yaw += jitter * (torch.rand((), generator=generator, dtype=dtype).item() - 0.5)
            fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=dtype)
            right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=dtype)
            down = torch.tensor([0.0, 0.0, -1.0], dtype=dtype)
            R = torch.stack([right, down, fwd])
            E = torch.eye(4, dtype=dtype)
            E[:3, :3] = R
            E[:3, 3] = -R @ torch.tensor([0.0, 0.0, height], dtype=dtype)
            mats[b, n] = K @ E
    return mats


def random_points(B, Q, P, extent=20.0, generator=None, dtype=torch.float64):
    """``[B, Q, P, 3]`` points uniform in ``[-extent, extent]^2 x [-2, 4]`` metres."""
    lo = torch.tensor([-extent, -extent, -2.0], dtype=dtype)
    hi = torch.tensor([extent, extent, 4.0], dtype=dtype)
    return torch.rand(B, Q, P, 3, generator=generator, dtype=dtype) * (hi - lo) + lo


def random_levels(B, N, C, shapes, generator=None, dtype=torch.float64):
    """One ``[B, N, C, h, w]`` standard-normal feature map per ``(h, w)`` of ``shapes``."""
    return [torch.randn(B, N, C, h, w, generator=generator, dtype=dtype) for h, w in shapes]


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


class _RerunGraph:
    """The CPU stand-in for a CUDA graph of ``fn()``: a replay reruns ``fn`` and copies its results into the
    tensors the capture returned, so they are overwritten in place as a CUDA graph's are."""

    def __init__(self, fn, device, pool=None):
        fn()  # the warm-up call, as the CUDA kind makes
        self.fn = fn
        self.outputs = fn()

    def pool(self):
        return None

    def replay(self) -> None:
        from ._graphs import ops_as_they_are

        with ops_as_they_are():  # the ops inside run as they are, as a CUDA graph's kernels do
            new = self.fn()
        if isinstance(new, torch.Tensor):
            self.outputs.copy_(new)
            return
        for old, value in zip(self.outputs, new):
            if isinstance(old, torch.Tensor):
                old.copy_(value)


@contextlib.contextmanager
def cpu_graph_replay():
    """Within the block, :func:`stgs_kernels.cuda_graphs` takes CPU calls too, each "graph" a rerun of the call into
    the same buffers: the caching, leasing and copying that CUDA graphs go through, tested without a GPU."""
    from ._graphs import GRAPH_KINDS

    before = GRAPH_KINDS.get("cpu")
    GRAPH_KINDS["cpu"] = _RerunGraph
    try:
        yield
    finally:
        if before is None:
            GRAPH_KINDS.pop("cpu", None)
        else:
            GRAPH_KINDS["cpu"] = before
