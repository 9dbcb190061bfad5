"""Lift multi-camera image features onto 3D points with one fused op (projection + bilinear sampling).

Six cameras on a ring, a 2-level feature pyramid, a few Gaussians with 9 reference points each: the
visibility mask from ``project_points`` drives a masked softmax over (points x cameras x levels), as
GaussianFormer's deformable attention does, and ``sample_multiview`` sums the weighted samples per query.
Runs on CPU or CUDA.

    python examples/sample_multiview.py [--device cpu|cuda]
"""

import argparse
import math

import torch

from stgs_kernels import project_points, quiet_warp, sample_multiview


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="all of Warp's messages")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--queries", type=int, default=1000)
    args = p.parse_args(argv)
    quiet_warp(verbose=args.debug)  # Warp's banner and load lines only with --debug
    device = args.device
    torch.manual_seed(0)
    B, N, C, G = 1, 6, 64, 4  # batch, cameras, channels, channel groups
    H, W = 256, 448  # image size
    levels = [(H // 8, W // 8), (H // 16, W // 16)]

    # lidar2img of N cameras looking outwards, 70 degree field of view, 1.5 m above the ground
    f = 0.5 * W / math.tan(math.radians(35))
    K4 = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    lidar2img = []
    for n in range(N):
        yaw = 2 * math.pi * n / N
        R = torch.tensor([[math.sin(yaw), -math.cos(yaw), 0], [0, 0, -1], [math.cos(yaw), math.sin(yaw), 0]])
        E = torch.eye(4)
        E[:3, :3] = R
        E[:3, 3] = -R @ torch.tensor([0.0, 0.0, 1.5])
        lidar2img.append(K4 @ E)
    lidar2img = torch.stack(lidar2img)[None].to(device)  # [B, N, 4, 4]

    features = [torch.randn(B, N, C, h, w, device=device, requires_grad=True) for h, w in levels]
    Q, P = args.queries, 9
    centres = (torch.rand(B, Q, 1, 3, device=device) - 0.5) * torch.tensor([60.0, 60.0, 4.0], device=device)
    points = (centres + 0.5 * torch.randn(B, Q, P, 3, device=device)).requires_grad_()

    logits = torch.randn(B, Q, P, N, len(levels), G, device=device, requires_grad=True)
    _, visible = project_points(points, lidar2img, (H, W))  # [B, Q, P, N]
    mask = visible[..., None, None].expand_as(logits)
    masked = logits.masked_fill(~mask, float("-inf")).permute(0, 1, 5, 2, 3, 4).flatten(3)  # [B, Q, G, P*N*L]
    weights = torch.nan_to_num(masked.softmax(-1)).unflatten(3, (P, N, len(levels))).permute(0, 1, 3, 4, 5, 2)

    out = sample_multiview(features, points, lidar2img, (H, W), weights)  # [B, Q, C]
    out.square().mean().backward()
    seen = visible.any(-1).float().mean().item()
    print(f"device {device}: {seen:.0%} of the points are seen by some camera; output {tuple(out.shape)}, "
          f"|grad points| {points.grad.norm():.3g}, |grad logits| {logits.grad.norm():.3g}")


if __name__ == "__main__":
    main()
