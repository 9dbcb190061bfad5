"""Gaussian queries, decoding and refinement."""

import torch

from stgs.model.gaussians import GaussianQueries, Refinement, decode, encode_means

PC = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)


def test_decode_ranges_and_mean_roundtrip():
    q = GaussianQueries(500, 16, seed=0)
    raw, emb = q(2)
    assert raw.shape == (2, 500, 28) and emb.shape == (2, 500, 16)
    g = decode(raw, PC, (0.08, 0.64))
    lo, hi = torch.tensor(PC[:3]), torch.tensor(PC[3:])
    assert ((g.means > lo) & (g.means < hi)).all()
    assert ((g.scales >= 0.08) & (g.scales <= 0.64)).all()
    torch.testing.assert_close(g.rotations.norm(dim=-1), torch.ones(2, 500))
    assert ((g.opacities > 0) & (g.opacities < 1)).all() and g.semantics.shape == (2, 500, 17)
    torch.testing.assert_close(encode_means(g.means, PC), raw[..., :3], atol=1e-3, rtol=1e-3)


def test_refinement_moves_means_within_bounds_and_has_gradients():
    torch.manual_seed(0)
    q = GaussianQueries(100, 16)
    raw, emb = q(1)
    emb = torch.randn(1, 100, 16, requires_grad=True)
    g = decode(raw, PC, (0.08, 0.64))
    ref = Refinement(16, 17, PC)
    new = ref(emb, raw, g.means)
    g2 = decode(new, PC, (0.08, 0.64))
    step = (g2.means - g.means).abs()
    assert (step <= torch.tensor([4.0, 4.0, 1.0]) + 1e-3).all() and step.sum() > 0
    g2.means.sum().backward()
    assert emb.grad.abs().sum() > 0
