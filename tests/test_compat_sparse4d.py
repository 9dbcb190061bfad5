"""The Sparse4D adapter against a reference of Sparse4D's documented semantics."""

import pytest
import torch

from stgs_kernels.compat.sparse4d import DeformableAggregationFunction as DAF
from stgs_kernels.compat.sparse4d import deformable_aggregation
from stgs_kernels.sampling import reference as ref
from stgs_kernels.testing import random_levels

from helpers import assert_close

SHAPES = [(8, 12), (4, 6), (2, 3)]


def make(bs, P, N, C, G, device, dtype=torch.float32, seed=None):
    gen = torch.Generator().manual_seed(seed) if seed is not None else None
    levels = random_levels(bs, N, C, SHAPES, generator=gen)
    flat, shapes, start = DAF.feature_maps_format(levels)
    # locations over [-0.2, 1.2]: some outside (must not count), some on the borders' half-pixel margins
    loc = torch.rand(bs, P, N, 2, generator=gen, dtype=torch.float64) * 1.4 - 0.2
    w = torch.rand(bs, P, N, len(SHAPES), G, generator=gen, dtype=torch.float64)
    move = dict(device=device, dtype=dtype)
    return (flat.to(**move).requires_grad_(), shapes, start, loc.to(**move).requires_grad_(),
            w.to(**move).requires_grad_())


@pytest.mark.parametrize("bs,P,N,C,G", [(1, 1, 1, 1, 1), (1, 300, 6, 16, 4), (2, 50, 3, 18, 3)])
def test_matches_reference(device, bs, P, N, C, G):
    flat, shapes, start, loc, w = make(bs, P, N, C, G, device)
    out = DAF.apply(flat, shapes, start, loc, w)
    ins64 = [t.detach().double().cpu().requires_grad_() for t in (flat, loc, w)]
    exp = ref.deformable_aggregation(ins64[0], shapes, start, ins64[1], ins64[2])
    assert tuple(out.shape) == (bs, P, C)
    assert_close(out, exp, rtol=1e-4, atol=1e-5, what="forward")
    go = torch.randn(out.shape, dtype=torch.float64)
    grads = torch.autograd.grad(out, [flat, loc, w], go.to(out))
    exp_grads = torch.autograd.grad(exp, ins64, go)
    for name, a, e in zip(["mc_ms_feat", "sampling_location", "weights"], grads, exp_grads):
        assert_close(a, e, rtol=1e-3, atol=1e-3, what=name)


def test_outside_locations_do_not_count(device):
    flat, shapes, start, loc, w = make(1, 8, 2, 4, 2, device, seed=1)
    loc = loc.detach().clone()
    loc[0, :, 0, 0] = 0.0  # exactly on the border: excluded (strict 0 < u)
    loc[0, :, 1, 1] = float("nan")
    out = deformable_aggregation(flat, shapes, start, loc, w)
    assert torch.count_nonzero(out) == 0
    gl = torch.autograd.grad(out.sum(), w)[0]
    assert torch.count_nonzero(gl) == 0


def test_gradcheck_float64(device):
    flat, shapes, start, loc, w = make(1, 3, 2, 4, 2, device, dtype=torch.float64, seed=2)
    with torch.no_grad():
        loc.clamp_(0.05, 0.95)  # keep gradcheck's steps away from the visibility step
    assert torch.autograd.gradcheck(lambda f, l_, w_: DAF.apply(f, shapes, start, l_, w_), (flat, loc, w),
                                    eps=1e-6, atol=1e-5)


def test_device_index_tables_and_format_roundtrip(device):
    flat, shapes, start, loc, w = make(2, 20, 3, 8, 2, device, seed=3)
    out_cpu_tables = DAF.apply(flat, shapes, start, loc, w)
    out_dev_tables = DAF.apply(flat, shapes.to(device), start.to(device), loc, w)
    assert_close(out_dev_tables, out_cpu_tables, rtol=1e-6, atol=1e-6)
    levels = DAF.feature_maps_format([flat, shapes, start], inverse=True)
    again = DAF.feature_maps_format(levels)
    assert torch.equal(again[0], flat) and torch.equal(again[1], shapes) and torch.equal(again[2], start)
    assert start.tolist() == [0, 96, 120]


def test_bad_input(device):
    flat, shapes, start, loc, w = make(1, 4, 2, 8, 2, device, seed=4)
    with pytest.raises(ValueError, match="v3"):
        DAF.apply(flat.flatten(1, 2), shapes, start, loc, w)
    with pytest.raises(ValueError, match="sampling_location"):
        DAF.apply(flat, shapes, start, loc[..., :1], w)
    with pytest.raises(ValueError, match="weights"):
        DAF.apply(flat, shapes, start, loc, w[..., :2, :])
    with pytest.raises(ValueError, match="groups"):
        DAF.apply(flat, shapes, start, loc, torch.rand(1, 4, 2, 3, 3, device=device))
    with pytest.raises(ValueError, match="spatial_shapes"):
        DAF.apply(flat, shapes[:2], start[:2], loc, w[..., :2, :])
