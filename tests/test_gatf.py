"""GATF: ego-motion alignment and the gated temporal fusion."""

import math

import pytest
import torch

from stgs.model.gatf import GTFF, align_points, check_rigid, current_to_history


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
