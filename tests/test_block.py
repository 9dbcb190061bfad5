"""An ST-GS block and the splatting head on a tiny setting: shapes and gradient flow."""

import pytest
import torch

from stgs.model.block import SplatHead, STGSBlock
from stgs.model.gaussians import GaussianQueries, decode, encode_means, range_bounds
from stgs_kernels import GridSpec, splat_gaussians
from stgs_kernels.testing import surround_lidar2img

from helpers import load_benchmark

PC = (-8.0, -8.0, -2.0, 8.0, 8.0, 2.0)


@pytest.mark.parametrize("self_encoding", [True, False])
def test_block_and_head_shapes_and_gradients(self_encoding):
    torch.manual_seed(0)
    B, K, D, N, img = 1, 60, 16, 6, (32, 48)
    cams = surround_lidar2img(B, N, img).float()
    feats = [torch.randn(B, N, D, h, w, requires_grad=True) for h, w in [(8, 12), (4, 6)]]
    queries = GaussianQueries(K, D, num_semantic=5)
    block = STGSBlock(D, num_semantic=5, num_groups=4, num_levels=2, num_points=9, pc_range=PC,
                      self_encoding=self_encoding, kernel_size=3)
    with torch.no_grad():
        block.cross_attention.weights_fc.weight.normal_(0, 0.1)
    raw, emb = queries(B)
    emb = emb + torch.randn_like(emb)
    emb2, raw2, points = block(emb, raw, feats, cams, img)
    assert emb2.shape == (B, K, D) and raw2.shape == raw.shape and points.shape == (B, K, 9, 3)
    grid = GridSpec.from_pc_range(PC, 0.5)
    logits = SplatHead(grid, PC, (0.08, 0.64))(raw2)
    assert logits.shape == (B, 6, 32, 32, 8)
    logits.square().mean().backward()
    assert queries.raw.grad is not None and queries.raw.grad.abs().sum() > 0
    assert feats[0].grad is not None and feats[0].grad.abs().sum() > 0
    if self_encoding:
        assert block.self_encoding.weight.grad is not None


def test_probabilistic_head_layout_and_bad_order():
    grid = GridSpec.from_pc_range(PC, 1.0)
    raw, _ = GaussianQueries(30, 8, num_semantic=4)(2)
    logits = SplatHead(grid, PC, (0.08, 0.64), mode="probabilistic")(raw)
    assert logits.shape == (2, 5, 16, 16, 4) and torch.isfinite(logits).all()
    # both modes' logits are channels-last in memory (the loss reads each voxel's row without a transposing copy)
    for head_logits in (logits, SplatHead(grid, PC, (0.08, 0.64))(raw)):
        assert head_logits.movedim(1, -1).is_contiguous()
    with pytest.raises(ValueError, match="operations"):
        STGSBlock(8, order=("cross_attention", "dance"))


@pytest.mark.parametrize("mean,scale,sigma", [((0.0, 0.0, -1.0), (100.0, 100.0, 8.0), 3.0),  # covers the grid
                                              ((1.3, -2.1, 0.4), (3.0, 2.0, 1.5), 2.0),  # support cuts it
                                              ((0.0, 0.0, 0.0), (2.0, 2.0, 2.0), 3.0)])
def test_empty_gaussian_equals_splatting_it(mean, scale, sigma):
    """The closed-form empty field is what the splatting kernel makes of GaussianFormer's empty Gaussian."""
    grid = GridSpec.from_pc_range(PC, 0.5)
    head = SplatHead(grid, PC, (0.08, 0.64), sigma=sigma, empty="gaussian", empty_logit=1.7,
                     empty_mean=mean, empty_scale=scale)
    splat = splat_gaussians(torch.tensor([[mean]]), torch.tensor([[scale]]), torch.tensor([[[1.0, 0, 0, 0]]]),
                            torch.ones(1, 1), torch.full((1, 1, 1), 1.7), grid, sigma=sigma)
    field = head.empty_channel(2)
    assert field.shape == (2, 1, *grid.shape)
    torch.testing.assert_close(field[1:], splat, atol=1e-6, rtol=1e-5)
    assert (splat == 0).any() == (scale[0] < 10)  # the cut cases do cut


def test_empty_gaussian_head_learns_its_scalar_and_rejects_bad_settings():
    grid = GridSpec.from_pc_range(PC, 1.0)
    raw, _ = GaussianQueries(30, 8, num_semantic=4)(2)
    head = SplatHead(grid, PC, (0.08, 0.64), empty="gaussian")
    logits = head(raw)
    assert logits.shape == (2, 5, 16, 16, 4)
    logits[:, -1].sum().backward()
    torch.testing.assert_close(head.empty.grad, head.empty_field.sum() * 2)
    with pytest.raises(ValueError, match="empty must be"):
        SplatHead(grid, PC, (0.08, 0.64), empty="void")
    with pytest.raises(ValueError, match="additive"):
        SplatHead(grid, PC, (0.08, 0.64), mode="probabilistic", empty="gaussian")
    with pytest.raises(ValueError, match="scales > 0"):
        SplatHead(grid, PC, (0.08, 0.64), empty="gaussian", empty_scale=(1.0, 0.0, 1.0))


def test_blocks_and_head_copy_no_host_values(device):
    """A block's and the head's forward and backward make no tensor of host numbers and read no value back: on
    CUDA each would wait for the GPU (their ranges are buffers on the device, ``range_bounds``)."""
    torch.manual_seed(0)
    B, K, D, N, img = 1, 60, 16, 6, (32, 48)
    cams = surround_lidar2img(B, N, img).float().to(device)
    feats = [torch.randn(B, N, D, h, w, device=device) for h, w in [(8, 12), (4, 6)]]
    block = STGSBlock(D, num_semantic=5, num_groups=4, num_levels=2, num_points=9, pc_range=PC,
                      kernel_size=3).to(device)
    head = SplatHead(GridSpec.from_pc_range(PC, 0.5), PC, (0.08, 0.64)).to(device)
    raw, emb = GaussianQueries(K, D, num_semantic=5).to(device)(B)
    def step():
        _, raw2, _ = block(emb, raw, feats, cams, img, check_cameras=False)
        head(raw2).square().mean().backward()

    assert load_benchmark("common").count_ops(step)["host_values"] == {}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decode_with_range_bounds_equals_decode_with_numbers(dtype):
    """``range_bounds`` gives :func:`decode` and :func:`encode_means` the values its 6 numbers give, bit for bit in
    float32 and float64 (a range that float32 cannot hold exactly), and refuses another count."""
    pc = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
    raw = torch.randn(2, 30, 16, dtype=dtype)
    assert torch.equal(decode(raw, range_bounds(pc), (0.1, 0.6)).means, decode(raw, pc, (0.1, 0.6)).means)
    means = decode(raw, pc, (0.1, 0.6)).means
    assert torch.equal(encode_means(means, range_bounds(pc)), encode_means(means, pc))
    with pytest.raises(ValueError, match="6 numbers"):
        range_bounds(pc[:4])


def test_a_block_pickled_before_its_range_buffer_gets_one_when_unpickled():
    """A block, head or refinement pickled whole before it kept ``pc_bounds`` gets the buffer when unpickled and
    computes as a new one (pickled modules of older versions keep working)."""
    import pickle

    torch.manual_seed(0)
    B, K, D, N, img = 1, 40, 16, 6, (32, 48)
    cams = surround_lidar2img(B, N, img).float()
    feats = [torch.randn(B, N, D, h, w) for h, w in [(8, 12), (4, 6)]]
    block = STGSBlock(D, num_semantic=5, num_groups=4, num_levels=2, num_points=9, pc_range=PC, kernel_size=3)
    head = SplatHead(GridSpec.from_pc_range(PC, 1.0), PC, (0.08, 0.64))
    raw, emb = GaussianQueries(K, D, num_semantic=5)(B)
    want = head(block(emb, raw, feats, cams, img)[1])
    old = []
    for module in (block, head, block.refine):
        copy = pickle.loads(pickle.dumps(module))
        del copy._buffers["pc_bounds"]  # as a module pickled before the buffer existed
        old.append(pickle.loads(pickle.dumps(copy)))
    old_block, old_head, _ = old
    assert all("pc_bounds" in m._buffers for m in (*old, old_block.refine))
    assert torch.equal(old_head(old_block(emb, raw, feats, cams, img)[1]), want)
