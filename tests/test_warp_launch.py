"""The launch helper: a recorded CPU launch replayed with new arguments and sizes gives what a fresh
``wp.launch`` gives, and a replay with arguments of the wrong rank or count is refused."""

import pytest
import torch
import warp as wp

from stgs_kernels import _warp
from stgs_kernels.splat import kernels as K


def _inverse_covariance(n, seed):
    gen = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 3, generator=gen) + 0.1
    r = torch.randn(n, 4, generator=gen)
    out = torch.full((n, 6), float("nan"))
    return s, r, out


def test_replayed_launches_match_fresh_ones():
    kernel = _warp.concrete_kernel(K.inverse_covariance_kernel, torch.float32)
    dev = _warp.device_of(torch.zeros(1))
    for n, seed in [(7, 0), (7, 1), (33, 2), (1, 3), (33, 4)]:  # the same and new sizes, new tensors each time
        s, r, out = _inverse_covariance(n, seed)
        _warp.launch(kernel, n, [s, r, _warp.scalar(torch.float32, 1e-4), out], like=s)
        want = torch.full((n, 6), float("nan"))
        wp.launch(kernel, dim=n, inputs=[wp.from_torch(s), wp.from_torch(r), 1e-4, wp.from_torch(want)], device=dev)
        assert torch.isfinite(out).all()
        assert torch.equal(out, want)


def test_a_replay_with_wrong_arguments_is_refused():
    kernel = _warp.concrete_kernel(K.inverse_covariance_kernel, torch.float32)
    s, r, out = _inverse_covariance(5, 0)
    _warp.launch(kernel, 5, [s, r, _warp.scalar(torch.float32, 1e-4), out], like=s)  # recorded
    with pytest.raises(TypeError, match="rank"):
        _warp.launch(kernel, 5, [s.reshape(-1), r, _warp.scalar(torch.float32, 1e-4), out], like=s)
    with pytest.raises(TypeError, match="arguments"):
        _warp.launch(kernel, 5, [s, r, out], like=s)
