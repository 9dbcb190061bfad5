"""Gaussian queries, their properties, and the refinement / GS head that decodes embeddings into them.

A Gaussian is stored *raw* as ``[..., 3 + 3 + 4 + 1 + S]``: mean logits (sigmoid into pc_range), scale
logits (sigmoid into scale_range), quaternion (w, x, y, z; normalised when decoded), opacity logit
(sigmoid) and S semantic logits (S = 17 non-empty classes). :func:`decode` turns raw into properties.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import nn

RAW_GEOMETRY = 11  # 3 mean + 3 scale + 4 rotation + 1 opacity


@dataclass
class Gaussians:
    """Decoded properties: means / scales ``[B, K, 3]`` (metres), rotations ``[B, K, 4]`` (unit), opacities
    ``[B, K]``, semantics ``[B, K, S]``."""

    means: torch.Tensor
    scales: torch.Tensor
    rotations: torch.Tensor
    opacities: torch.Tensor
    semantics: torch.Tensor


def _logit(p: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    p = p.clamp(eps, 1 - eps)
    return torch.log(p / (1 - p))


def range_bounds(pc_range: Sequence[float]) -> torch.Tensor:
    """``pc_range`` (x, y, z min, then max) as the float64 ``[2, 3]`` tensor (min; max) that :func:`decode` and
    :func:`encode_means` take in its place: a module keeps it as a buffer on its device, so that no call copies
    the numbers to the GPU (such a copy waits for the GPU to finish its queued work)."""
    if len(pc_range) != 6:
        raise ValueError(f"pc_range must hold 6 numbers (x, y, z min, then max), got {len(pc_range)}")
    return torch.tensor([float(v) for v in pc_range], dtype=torch.float64).reshape(2, 3)


class RangeBounds:
    """For modules with a ``pc_range``: :meth:`keep_bounds` registers its :func:`range_bounds` as the buffer
    ``pc_bounds`` (not saved in state dicts), and a module pickled before it had one gets it when unpickled."""

    def keep_bounds(self) -> None:
        self.register_buffer("pc_bounds", range_bounds(self.pc_range), persistent=False)

    def __setstate__(self, state):
        super().__setstate__(state)
        if "pc_bounds" not in self._buffers:
            self.keep_bounds()


def _bounds(pc_range, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(min, max) ``[3]`` each in ``like``'s dtype and device, from 6 numbers or a :func:`range_bounds` tensor."""
    if isinstance(pc_range, torch.Tensor):
        bounds = pc_range.to(device=like.device, dtype=like.dtype)  # no copy on the device it lives on
        return bounds[0], bounds[1]
    return like.new_tensor(pc_range[:3]), like.new_tensor(pc_range[3:])


def decode(raw: torch.Tensor, pc_range, scale_range: Sequence[float]) -> Gaussians:
    """The Gaussians of the raw properties ``raw [B, K, 11 + C]``: means squashed into ``pc_range``, scales into
    ``scale_range``, rotations normalised, opacities through a sigmoid, the features as they are. ``pc_range``:
    6 numbers, or their :func:`range_bounds` tensor (what the model's modules pass: no host-to-device copy)."""
    lo, hi = _bounds(pc_range, raw)
    means = lo + (hi - lo) * torch.sigmoid(raw[..., 0:3])
    scales = scale_range[0] + (scale_range[1] - scale_range[0]) * torch.sigmoid(raw[..., 3:6])
    rotations = torch.nn.functional.normalize(raw[..., 6:10], dim=-1, eps=1e-12)
    return Gaussians(means, scales, rotations, torch.sigmoid(raw[..., 10]), raw[..., RAW_GEOMETRY:])


def encode_means(means: torch.Tensor, pc_range) -> torch.Tensor:
    """Inverse of the mean part of :func:`decode` (clamped just inside the range); ``pc_range`` as there."""
    lo, hi = _bounds(pc_range, means)
    return _logit((means - lo) / (hi - lo))


class GaussianQueries(nn.Module):
    """K learnable Gaussians (raw properties) with D-channel embeddings, expanded to a batch."""

    def __init__(self, num_gaussians: int = 25_600, embed_dims: int = 128, num_semantic: int = 17,
                 init_opacity: float = 0.1, seed: int = 0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        raw = torch.zeros(num_gaussians, RAW_GEOMETRY + num_semantic)
        raw[:, 0:3] = _logit(torch.rand(num_gaussians, 3, generator=gen))  # uniform over the range
        raw[:, 3:6] = _logit(torch.full((num_gaussians, 3), 0.25))
        raw[:, 6] = 1.0  # identity rotation
        raw[:, 10] = _logit(torch.tensor(init_opacity))
        self.raw = nn.Parameter(raw)
        self.embedding = nn.Parameter(torch.zeros(num_gaussians, embed_dims))

    def forward(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """-> raw ``[B, K, 11 + S]``, embeddings ``[B, K, D]``."""
        return self.raw[None].expand(batch, -1, -1), self.embedding[None].expand(batch, -1, -1)


class Refinement(RangeBounds, nn.Module):
    """GS head: an MLP decodes each embedding into new Gaussian properties. The mean moves by a metric delta
    bounded per axis (``tanh * max_delta``, GaussianFormer's [4, 4, 1] m by default); scale, rotation,
    opacity and semantics are predicted anew."""

    def __init__(self, embed_dims: int = 128, num_semantic: int = 17, pc_range: Sequence[float] = None,
                 max_delta: Sequence[float] = (4.0, 4.0, 1.0)):
        super().__init__()
        self.pc_range = tuple(pc_range)
        self.keep_bounds()
        self.register_buffer("max_delta", torch.tensor(max_delta, dtype=torch.float32), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(embed_dims, embed_dims), nn.ReLU(inplace=True),
                                 nn.Linear(embed_dims, embed_dims), nn.ReLU(inplace=True),
                                 nn.Linear(embed_dims, RAW_GEOMETRY + num_semantic))

    def forward(self, embeddings: torch.Tensor, raw: torch.Tensor, means: torch.Tensor) -> torch.Tensor:
        """-> the refined raw Gaussians ``[B, K, 11 + S]``."""
        out = self.mlp(embeddings)
        new_means = means + torch.tanh(out[..., 0:3]) * self.max_delta.to(out.dtype)
        return torch.cat([encode_means(new_means, self.pc_bounds), out[..., 3:]], dim=-1)
