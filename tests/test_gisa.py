"""GISA reference points against hand-computed cases."""

import math

import pytest
import torch

from stgs.model.gisa import (
    GSFA,
    GaussianGuidedOffsets,
    ReferencePoints,
    ViewGuidedOffsets,
    azimuth_rotation,
    gga_pattern,
    vga_pattern,
)


def test_patterns():
    g = gga_pattern(9)
    assert g.shape == (9, 3) and torch.equal(g[0], torch.zeros(3)) and (g[1:].abs() == 1).all()
    assert gga_pattern(27).shape == (27, 3)
    v = vga_pattern(9)
    assert v.shape == (9, 3) and (v[:, 0] == 0).all()
    assert sorted(set(v[:, 1].tolist())) == [-1.0, 0.0, 1.0] and sorted(set(v[:, 2].tolist())) == [-1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="GGA"):
        gga_pattern(10)


def test_gga_rotates_and_scales_in_the_gaussian_frame():
    gga = GaussianGuidedOffsets(9, init_scale=2.0)
    scales = torch.tensor([[[1.0, 0.5, 0.25]]])
    half = math.sqrt(0.5)
    rot = torch.tensor([[[half, 0.0, 0.0, half]]])  # 90 degrees about z: x -> y, y -> -x
    out = gga(torch.zeros(1, 1, 9, 3), scales, rot)
    local = 2.0 * gga_pattern(9) * torch.tensor([1.0, 0.5, 0.25])
    expected = torch.stack([-local[:, 1], local[:, 0], local[:, 2]], -1)
    torch.testing.assert_close(out[0, 0], expected)
    # the learned offset is added before the transform
    learned = torch.zeros(1, 1, 9, 3)
    learned[..., 0] = 1.0
    moved = gga(learned, scales, rot) - out
    torch.testing.assert_close(moved[0, 0], torch.tensor([[0.0, 1.0, 0.0]]).expand(9, 3))


def test_vga_turns_with_the_azimuth():
    vga = ViewGuidedOffsets(9, init_scale=0.5)
    means = torch.tensor([[[0.0, 10.0, 0.0]]])  # azimuth 90 degrees: local x (the ray) -> +y, local y -> -x
    out = vga(torch.zeros(1, 1, 9, 3), means)
    local = 0.5 * vga_pattern(9)
    expected = torch.stack([-local[:, 1], local[:, 0], local[:, 2]], -1)
    torch.testing.assert_close(out[0, 0], expected)
    R = azimuth_rotation(torch.tensor([1.0, 1.0, 5.0]))
    half = math.sqrt(0.5)
    torch.testing.assert_close(R @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([half, half, 0.0]))


@pytest.mark.parametrize("bias,pick", [(60.0, "g"), (-60.0, "v")])
def test_gsfa_gate_extremes_pick_one_branch(bias, pick):
    gsfa = GSFA(8)
    with torch.no_grad():
        gsfa.gate.weight.zero_()
        gsfa.gate.bias.fill_(bias)
    d_g, d_v, d_c = torch.randn(3, 2, 5, 9, 3).unbind(0)
    fused, lam = gsfa(d_g, d_v, d_c)
    torch.testing.assert_close(fused, d_g if pick == "g" else d_v)
    assert lam.shape == (2, 5, 9)


def test_reference_points_shapes_gradients_and_ablations():
    torch.manual_seed(0)
    B, K, D, M = 2, 7, 16, 9
    q = torch.randn(B, K, D, requires_grad=True)
    m = torch.randn(B, K, 3) * 10
    s = torch.rand(B, K, 3) + 0.1
    r = torch.nn.functional.normalize(torch.randn(B, K, 4), dim=-1)
    full = ReferencePoints(D, M, gate_dim=8)
    with torch.no_grad():
        full.offsets.weight.normal_(0, 0.1)
    pts, lam = full(q, m, s, r)
    assert pts.shape == (B, K, M, 3) and lam.shape == (B, K, M)
    pts.square().sum().backward()
    assert q.grad.abs().sum() > 0 and full.gga.scale.grad is not None and full.vga.scale.grad is not None
    for kw in (dict(use_gga=False), dict(use_vga=False), dict(use_gga=False, use_vga=False)):
        p, g = ReferencePoints(D, M, **kw)(q, m, s, r)
        assert p.shape == (B, K, M, 3) and g is None
    # zero-initialised Phi: without VGA the points are exactly m + R S s^G pattern
    p, _ = ReferencePoints(D, M, use_vga=False)(q, m, s, r)
    expected = m[..., None, :] + GaussianGuidedOffsets(M)(torch.zeros(B, K, M, 3), s, r)
    torch.testing.assert_close(p, expected)


def test_baseline_is_gaussianformers_fixed_and_learnable_key_points():
    torch.manual_seed(0)
    B, K, D, M = 1, 3, 8, 9
    q = torch.randn(B, K, D, requires_grad=True)
    m = torch.randn(B, K, 3) * 5
    s = torch.rand(B, K, 3) + 0.2
    # 90 degrees about z: local x -> world y, local y -> world -x
    r = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]).expand(B, K, 4)
    ref = ReferencePoints(D, M, use_gga=False, use_vga=False)
    assert ref.offsets is None and ref.gga is None and ref.vga is None  # no unused parameters (DDP)
    with torch.no_grad():
        ref.baseline.learnable.weight.zero_()
    p, lam = ref(q, m, s, r)
    assert lam is None and p.shape == (B, K, M, 3)
    sx, sy, sz = s.unbind(-1)
    z = torch.zeros_like(sx)
    hand = torch.stack([torch.stack([z, z, z], -1),
                        torch.stack([z, 0.45 * sx, z], -1), torch.stack([z, -0.45 * sx, z], -1),
                        torch.stack([-0.45 * sy, z, z], -1), torch.stack([0.45 * sy, z, z], -1),
                        torch.stack([z, z, 0.45 * sz], -1), torch.stack([z, z, -0.45 * sz], -1),
                        torch.stack([z, z, z], -1), torch.stack([z, z, z], -1)], dim=2)  # learnable: sigmoid(0) - 0.5
    torch.testing.assert_close(p, m[..., None, :] + hand)
    with torch.no_grad():
        ref.baseline.learnable.bias.fill_(50.0)  # sigmoid -> 1: the learnable points reach +0.5 S
    p, _ = ref(q, m, s, r)
    want = (m + torch.stack([-0.5 * sy, 0.5 * sx, 0.5 * sz], -1))[:, :, None].expand(B, K, 2, 3)
    torch.testing.assert_close(p[:, :, 7:], want)
    p.sum().backward()
    assert ref.baseline.learnable.weight.grad is not None
    with pytest.raises(ValueError, match="M >= 7"):
        ReferencePoints(D, 4, use_gga=False, use_vga=False)
