"""GISA's deformable cross-attention: masked softmax and the attention module."""

import pytest
import torch

from stgs.config import STGSConfig
from stgs.model.attention import GaussianCrossAttention, masked_group_softmax
from stgs_kernels import project_points, sample_multiview
from stgs_kernels.testing import surround_lidar2img


def _softmax_per_query(logits, visible):
    """masked_group_softmax spelled out: per (query, group), a softmax over its visible samples' logits."""
    B, K, M, N, L, G = logits.shape
    out = torch.zeros_like(logits)
    for b in range(B):
        for k in range(K):
            seen = visible[b, k]  # [M, N]
            if seen.any():
                for g in range(G):
                    x = logits[b, k, ..., g][seen]  # [visible, L]
                    out[b, k, ..., g][seen] = torch.softmax(x.reshape(-1), 0).reshape(x.shape)
    return out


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


@pytest.mark.parametrize("layout", ["contiguous", "permuted"])
def test_masked_group_softmax_against_a_softmax_per_query(layout):
    gen = torch.Generator().manual_seed(5)
    logits = torch.randn(2, 4, 3, 2, 2, 3, generator=gen, dtype=torch.float64)
    if layout == "permuted":  # a [B, K, N, M, L, G] tensor seen as [B, K, M, N, L, G]
        logits = logits.transpose(2, 3).contiguous().transpose(2, 3)
    visible = torch.rand(2, 4, 3, 2, generator=gen) > 0.5
    visible[1, 2] = False
    w = masked_group_softmax(logits, visible)
    assert w.is_contiguous()  # as sample_multiview reads it, without a copy
    torch.testing.assert_close(w, _softmax_per_query(logits, visible), rtol=1e-12, atol=1e-12)
    # a NaN logit of a sample that is seen poisons its group (bad input is not hidden); unseen ones do not count
    bad = logits.clone()
    m, n = visible[0, 0].nonzero()[0]
    bad[0, 0, m, n, 0, 1] = float("nan")
    bad[1, 2, 0, 0, 0, 0] = float("nan")  # in a query that sees nothing: its weights stay 0
    w = masked_group_softmax(bad, visible)
    assert w[0, 0, ..., 1].isnan().all() and not w[0, 0, ..., 0].isnan().any()
    assert (w[1, 2] == 0).all() and not w[1].isnan().any()


@pytest.mark.parametrize("camera_embed", [True, False])
def test_attention_against_the_weights_of_every_query_camera_row(camera_embed):
    """The attention sums fc(query) and W @ camera embedding into the softmax's layout: the same weights, outputs
    and gradients as the fc over every (query, camera) row of query + camera embedding (float64)."""
    torch.manual_seed(3)
    B, K, M, N, D, img = 2, 30, 4, 3, 8, (64, 96)
    cams = surround_lidar2img(B, N, img).double()
    feats = [torch.randn(B, N, D, h, w, dtype=torch.float64, requires_grad=True) for h, w in [(8, 12), (4, 6)]]
    attn = GaussianCrossAttention(D, num_groups=2, num_levels=2, num_points=M, use_camera_embed=camera_embed)
    attn = attn.double()
    with torch.no_grad():
        attn.weights_fc.weight.normal_(0, 0.5)
        attn.weights_fc.bias.normal_(0, 0.5)
    q = torch.randn(B, K, D, dtype=torch.float64, requires_grad=True)
    pts = ((torch.rand(B, K, M, 3, dtype=torch.float64) - 0.5) * torch.tensor([40.0, 40.0, 4.0])).requires_grad_()

    def rows(q, pts, feats):
        feat = q[:, :, None] + attn.camera_encoder(cams[:, :, :3].reshape(B, N, 12))[:, None] if camera_embed \
            else q[:, :, None].expand(B, K, N, D)
        logits = attn.weights_fc(feat).reshape(B, K, N, M, 2, 2).permute(0, 1, 3, 2, 4, 5)
        _, visible = project_points(pts, cams, img)
        w = _softmax_per_query(logits, visible)
        return q + attn.output_proj(sample_multiview(feats, pts, cams, img, w))

    out = attn(q, pts, feats, cams, img)
    want = rows(q, pts, feats)
    torch.testing.assert_close(out, want, rtol=1e-10, atol=1e-10)
    params = [p for p in attn.parameters() if p.requires_grad]
    g = torch.randn(out.shape, dtype=torch.float64)
    got = torch.autograd.grad(out, [q, pts, *feats, *params], g, allow_unused=True)
    exp = torch.autograd.grad(want, [q, pts, *feats, *params], g, allow_unused=True)
    for a, b in zip(got, exp):
        assert (a is None) == (b is None)
        if a is not None:
            torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)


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


def test_attention_benchmark_smoke_run(tmp_path):
    from helpers import load_benchmark

    bench = load_benchmark("attention")
    out = tmp_path / "attention.json"
    results = bench.main(["--preset", "synthetic", "--device", "cpu", "--small", "--repeats", "1", "--json", str(out)])
    assert out.exists() and results["queries"] == 24
    row = results["attention"]
    assert row["forward_ms"] > 0 and row["forward_backward_ms"] > 0
    # the inputs reach every part of the module: some samples are seen, their weights are not uniform
    attn, q, pts, feats, cams, image = bench.inputs(STGSConfig.preset("synthetic"), torch.device("cpu"), small=True)
    _, visible = project_points(pts, cams, image)
    assert 0 < visible.float().mean() < 1 and attn.weights_fc.weight.abs().sum() > 0
