"""Synthetic surround cameras and sampling inputs shared by the sampling tests and benchmark."""

import math

import torch


def surround_lidar2img(B, N, image_size, fov_deg=70.0, height=1.5, jitter=0.0, generator=None, dtype=torch.float64):
    """``[B, N, 4, 4]`` lidar2img of N cameras on a ring looking outwards (x right, y down, z forward)."""
    H, W = image_size
    f = 0.5 * W / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=dtype)
    mats = torch.empty(B, N, 4, 4, dtype=dtype)
    for b in range(B):
        for n in range(N):
            yaw = 2 * math.pi * n / N
            if jitter:
                yaw += jitter * (torch.rand((), generator=generator, dtype=dtype).item() - 0.5)
            fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0], dtype=dtype)
            right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0], dtype=dtype)
            down = torch.tensor([0.0, 0.0, -1.0], dtype=dtype)
            R = torch.stack([right, down, fwd])
            E = torch.eye(4, dtype=dtype)
            E[:3, :3] = R
            E[:3, 3] = -R @ torch.tensor([0.0, 0.0, height], dtype=dtype)
            mats[b, n] = K @ E
    return mats


def random_points(B, Q, P, extent=20.0, generator=None, dtype=torch.float64):
    lo = torch.tensor([-extent, -extent, -2.0], dtype=dtype)
    hi = torch.tensor([extent, extent, 4.0], dtype=dtype)
    return torch.rand(B, Q, P, 3, generator=generator, dtype=dtype) * (hi - lo) + lo


def random_levels(B, N, C, shapes, generator=None, dtype=torch.float64):
    return [torch.randn(B, N, C, h, w, generator=generator, dtype=dtype) for h, w in shapes]
