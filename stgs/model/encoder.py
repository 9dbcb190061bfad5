"""Image encoders giving L feature levels of D channels at strides 4, 8, 16, 32, ... (an FPN's output).

``TinyImageEncoder`` is a small conv stack for tests and the synthetic world; ResNet backbones with DCN
(the paper's) come with the torchvision-based encoder.
"""

from __future__ import annotations

import torch
from torch import nn


class TinyImageEncoder(nn.Module):
    """images ``[M, 3, H, W]`` in [0, 1] -> L tensors ``[M, D, H / 4 / 2^l, W / 4 / 2^l]``."""

    def __init__(self, embed_dims: int = 64, num_levels: int = 4, width: int = 32):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, width, 3, 2, 1), nn.ReLU(inplace=True),
                                  nn.Conv2d(width, width, 3, 2, 1), nn.ReLU(inplace=True))
        self.stages = nn.ModuleList([nn.Identity()] + [
            nn.Sequential(nn.Conv2d(width, width, 3, 2, 1), nn.ReLU(inplace=True)) for _ in range(num_levels - 1)])
        self.lateral = nn.ModuleList([nn.Conv2d(width, embed_dims, 1) for _ in range(num_levels)])
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> list:
        x = self.stem((images - self.mean) / self.std)
        levels = []
        for stage, lateral in zip(self.stages, self.lateral):
            x = stage(x)
            levels.append(lateral(x))
        return levels
