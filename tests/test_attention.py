"""GISA's deformable cross-attention: masked softmax and the attention module."""

import torch

from stgs_kernels.testing import surround_lidar2img
from stgs.model.attention import GaussianCrossAttention, masked_group_softmax


def test_masked_group_softmax():
    torch.manual_seed(0)
    logits = torch.randn(2, 3, 4, 2, 2, 3)
    visible = torch.rand(2, 3, 4, 2) > 0.5
    visible[0, 0] = False  # a query that sees nothing
    visible[0, 1] = False
    visible[0, 1, 2, 1] = True  # and one that sees a single sample
    w = masked_group_softmax(logits, visible)
    sums = w.sum(dim=(2, 3, 4))  # [B, K, G]
    assert torch.count_nonzero(w[0, 0]) == 0
    torch.testing.assert_close(w[0, 1, 2, 1].sum(0), torch.ones(3))
    seen = visible.flatten(2).any(-1)
    torch.testing.assert_close(sums[seen], torch.ones_like(sums[seen]))
    assert torch.count_nonzero(w * ~visible[..., None, None]) == 0


def test_attention_shapes_gradients_and_invisible_weights():
    torch.manual_seed(1)
    B, K, M, N, D, img = 1, 40, 9, 6, 16, (64, 96)
    cams = surround_lidar2img(B, N, img).float()
    feats = [torch.randn(B, N, D, h, w, requires_grad=True) for h, w in [(8, 12), (4, 6)]]
    attn = GaussianCrossAttention(D, num_groups=4, num_levels=2, num_points=M)
    with torch.no_grad():
        attn.weights_fc.weight.normal_(0, 0.1)
    q = torch.randn(B, K, D, requires_grad=True)
    pts = (torch.rand(B, K, M, 3) - 0.5) * torch.tensor([40.0, 40.0, 4.0])
    pts.requires_grad_()
    out = attn(q, pts, feats, cams, img)
    assert out.shape == (B, K, D)
    out.square().sum().backward()
    for t in (q, pts, *feats, attn.weights_fc.weight, attn.camera_encoder[0].weight):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0
    # points no camera sees: the query keeps its embedding (residual only, zero attention)
    far = torch.zeros(B, K, M, 3)
    far[..., 2] = 1.5  # at the camera centres: depth 0 everywhere
    out_far = attn(q.detach(), far, [f.detach() for f in feats], cams, img)
    torch.testing.assert_close(out_far, q.detach() + attn.output_proj.bias.detach())


def test_attention_under_bfloat16_autocast_reads_bfloat16_features():
    # an autocast FPN hands over bfloat16 features: the module runs, they get bfloat16 gradients, and the result
    # stays near the float32 run (the sampling itself sums in float32; autocast's linear layers do not)
    torch.manual_seed(2)
    B, K, M, N, D, img = 1, 30, 9, 6, 16, (64, 96)
    cams = surround_lidar2img(B, N, img).float()
    feats = [torch.randn(B, N, D, h, w) for h, w in [(8, 12), (4, 6)]]
    attn = GaussianCrossAttention(D, num_groups=4, num_levels=2, num_points=M)
    with torch.no_grad():
        attn.weights_fc.weight.normal_(0, 0.1)
    q = torch.randn(B, K, D)
    pts = (torch.rand(B, K, M, 3) - 0.5) * torch.tensor([40.0, 40.0, 4.0])
    expected = attn(q, pts, feats, cams, img)
    half = [f.bfloat16().requires_grad_() for f in feats]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = attn(q, pts, half, cams, img)
    out.float().square().sum().backward()
    for f in half:
        assert f.grad is not None and f.grad.dtype == torch.bfloat16 and torch.isfinite(f.grad).all()
    torch.testing.assert_close(out.float(), expected, rtol=5e-2, atol=5e-2)
