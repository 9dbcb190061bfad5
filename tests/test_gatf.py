"""GATF: ego-motion alignment and the gated temporal fusion."""

import math

import pytest
import torch

from stgs.model.gatf import GTFF, align_points, check_rigid, current_to_history

from helpers import assert_close


def rigid(yaw, t):
    p = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    p[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    p[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return p


def test_static_world_points_agree_across_frames():
    poses = torch.stack([rigid(0.1, [5.0, 1.0, 0.0]), rigid(0.3, [7.0, 2.0, 0.1]), rigid(0.35, [9.5, 3.0, 0.1])])[None]
    pts = torch.randn(1, 50, 9, 3, dtype=torch.float64) * 20  # reference points in the current frame
    T = current_to_history(poses)
    world_now = align_points(pts, poses[:, -1])
    for t in range(3):
        in_t = align_points(pts, T[:, t])
        torch.testing.assert_close(align_points(in_t, poses[:, t]), world_now)
    torch.testing.assert_close(T[:, -1], torch.eye(4, dtype=torch.float64)[None])


def test_non_rigid_poses_raise():
    bad = rigid(0.2, [1.0, 2.0, 3.0])
    bad[0, 0] *= 1.1
    with pytest.raises(ValueError, match="rigid"):
        check_rigid(bad)
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="rigid"):
        current_to_history(mirror[None, None])
    nan = rigid(0.0, [0.0, 0.0, 0.0])
    nan[0, 3] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        check_rigid(nan)


@pytest.mark.parametrize("mode", ["paper", "history"])
def test_gtff_shapes_and_gradients(mode):
    torch.manual_seed(0)
    q = torch.randn(2, 3, 11, 16, requires_grad=True)
    fused = GTFF(16, 3, mode)(q)
    assert fused.shape == (2, 11, 16)
    fused.square().sum().backward()
    assert q.grad[:, 0].abs().sum() > 0 and q.grad[:, -1].abs().sum() > 0  # history reaches the output


def test_gtff_history_mode_uses_history_values():
    torch.manual_seed(1)
    g = GTFF(8, 2, "history")
    q = torch.randn(1, 2, 5, 8)
    q2 = q.clone()
    q2[:, 0] += 1.0
    assert not torch.allclose(g(q), g(q2))
    single = GTFF(8, 1, "history")(q[:, 1:])
    assert single.shape == (1, 5, 8)
    with pytest.raises(ValueError, match="embeddings"):
        g(q[:, :1])
    with pytest.raises(ValueError, match="gtff"):
        GTFF(8, 2, "both")


@pytest.mark.parametrize("camera_embed", [True, False])
def test_frames_in_one_attention_call_equal_a_call_per_frame(device, camera_embed):
    """GATF reads every frame of the clip in one cross-attention call (``Frames``, frame-major): in float64 the
    fused embedding and every gradient equal a call per frame at the points moved into it (the current frame's
    as they are), the frames' embeddings stacked oldest first, as eq. 14-17 spell it (B = 2, T = 3)."""
    from stgs.model.attention import FlatFeatures, Frames
    from stgs.model.block import STGSBlock
    from stgs_kernels.testing import surround_lidar2img

    torch.manual_seed(3)
    B, T, N, K, D, img = 2, 3, 6, 40, 16, (32, 48)
    block = STGSBlock(D, num_semantic=5, num_groups=4, num_levels=2, num_points=9,
                      pc_range=(-8.0, -8.0, -2.0, 8.0, 8.0, 2.0), kernel_size=3).double().to(device)
    block.cross_attention.camera_encoder = block.cross_attention.camera_encoder if camera_embed else None
    with torch.no_grad():
        block.cross_attention.weights_fc.weight.normal_(0, 0.1)
    gtff = GTFF(D, T).double().to(device)
    levels = [torch.randn(B, T, N, D, h, w, dtype=torch.float64, device=device, requires_grad=True)
              for h, w in [(8, 12), (4, 6)]]
    l2i = surround_lidar2img(B, N, img).double()[:, None].expand(B, T, N, 4, 4).clone().to(device)
    l2i[:, :-1, :, :3, 3] += torch.randn(B, T - 1, N, 3, dtype=torch.float64, device=device) * 0.2
    poses = torch.eye(4, dtype=torch.float64).repeat(B, T, 1, 1)
    poses[..., 0, 3] = torch.arange(T, dtype=torch.float64) * 0.7
    poses[1, :, 1, 3] = -torch.arange(T, dtype=torch.float64) * 0.4
    transforms = current_to_history(poses).to(device)
    emb = torch.randn(B, K, D, dtype=torch.float64, device=device, requires_grad=True)
    points = (torch.rand(B, K, 9, 3, dtype=torch.float64, device=device) * 12 - 6).requires_grad_(True)
    grads_of = [emb, points, *levels, *block.parameters(), *gtff.parameters()]

    frames = Frames.of(levels, l2i, transforms)
    assert frames.num_frames == T
    assert torch.equal(frames.current().flat, FlatFeatures.of([f[:, -1] for f in levels]).flat)
    got = block.attend(emb, points, frames.current(), l2i[:, -1], img, frames, gtff, check_cameras=False)
    norm, attn = block.norms["cross_attention"], block.cross_attention
    each = [norm(attn(emb, align_points(points, transforms[:, t]) if t < T - 1 else points,
                      FlatFeatures.of([f[:, t] for f in levels]), l2i[:, t], img, check_cameras=False))
            for t in range(T)]
    want = gtff(torch.stack(each, dim=1))
    assert_close(got, want, rtol=1e-10, atol=1e-12)
    weights = torch.randn_like(want)
    dgot = torch.autograd.grad((got * weights).sum(), grads_of, allow_unused=True)
    dwant = torch.autograd.grad((want * weights).sum(), grads_of, allow_unused=True)
    for a, b in zip(dgot, dwant):
        assert (a is None) == (b is None)
        if b is not None:
            assert_close(a, b, rtol=1e-9, atol=1e-11 * float(b.abs().max() + 1))
    # one frame: the plain call
    assert torch.equal(block.attend(emb, points, frames.current(), l2i[:, -1], img, None, gtff, check_cameras=False),
                       norm(attn(emb, points, frames.current(), l2i[:, -1], img, check_cameras=False)))
    with pytest.raises(ValueError, match="frames"):
        attn(emb, points, frames.features, frames.lidar2img, img, frames=2)
