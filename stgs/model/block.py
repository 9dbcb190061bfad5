"""One ST-GS encoder block (GISA cross-attention, FFN, optional self-encoding, refinement) and the splatting
head that turns Gaussians into occupancy logits.

Default operation order (GaussianFormer's): cross-attention -> FFN -> self-encoding -> refinement, each
followed by a LayerNorm (residual inside attention and self-encoding); ``order`` makes it a config value.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from torch import nn

from stgs_kernels import GridSpec, SubmanifoldConv3d, splat_gaussians

from .attention import Frames, GaussianCrossAttention
from .gaussians import RangeBounds, Refinement, decode
from .gisa import ReferencePoints

DEFAULT_ORDER = ("cross_attention", "ffn", "self_encoding", "refine")


class FFN(nn.Module):
    """The blocks' feed-forward layer: ``x + MLP(x)`` (two linear layers, ReLU and dropout), ``[..., D]``."""

    def __init__(self, embed_dims: int, hidden: int, dropout: float = 0.0):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(embed_dims, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                 nn.Linear(hidden, embed_dims), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class STGSBlock(RangeBounds, nn.Module):
    """forward(embeddings ``[B, K, D]``, raw Gaussians ``[B, K, 11 + S]``, features (L levels of
    ``[B, N, D, H_l, W_l]``), lidar2img ``[B, N, 4, 4]``, image_size, history=None (:class:`Frames`), gtff=None)
    -> (embeddings, raw, reference points). See :meth:`attend` for the temporal fusion."""

    def __init__(self, embed_dims: int = 128, num_semantic: int = 17, num_groups: int = 4, num_levels: int = 4,
                 num_points: int = 9, pc_range: Sequence[float] = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0),
                 scale_range: Sequence[float] = (0.08, 0.64), self_encoding: bool = True, grid_size: float = 0.5,
                 kernel_size: int = 5, ffn_hidden: Optional[int] = None, use_gga: bool = True,
                 use_vga: bool = True, order: Sequence[str] = DEFAULT_ORDER):
        super().__init__()
        unknown = set(order) - set(DEFAULT_ORDER)
        if unknown:
            raise ValueError(f"unknown block operations {sorted(unknown)}; choose from {DEFAULT_ORDER}")
        self.pc_range, self.scale_range = tuple(pc_range), tuple(scale_range)
        self.keep_bounds()
        self.order = tuple(op for op in order if op != "self_encoding" or self_encoding)
        self.points = ReferencePoints(embed_dims, num_points, use_gga=use_gga, use_vga=use_vga)
        self.cross_attention = GaussianCrossAttention(embed_dims, num_groups, num_levels, num_points)
        self.ffn = FFN(embed_dims, ffn_hidden or 2 * embed_dims)
        self.self_encoding = SubmanifoldConv3d(embed_dims, embed_dims, kernel_size, grid_size, pc_range) \
            if self_encoding else None
        self.refine = Refinement(embed_dims, num_semantic, pc_range)
        self.norms = nn.ModuleDict({op: nn.LayerNorm(embed_dims) for op in ("cross_attention", "ffn", "self_encoding")
                                    if op in self.order})

    def attend(self, embeddings, points, features, lidar2img, image_size, history: Optional[Frames] = None,
               gtff=None, check_cameras: bool = True):
        """The cross-attention step; with ``history`` (the clip's :class:`Frames`, the current frame last) and a
        ``gtff`` module, the same attention reads every frame at the reference points moved into it (eq. 14), all
        frames in one call, and GTFF fuses them (GATF)."""
        norm = self.norms["cross_attention"]
        if gtff is None or history is None or history.num_frames == 1:
            return norm(self.cross_attention(embeddings, points, features, lidar2img, image_size,
                                             check_cameras=check_cameras))
        # every frame's GISA-updated embedding (eq. 4 with the points moved into that frame), then GTFF
        T, (B, K, D) = history.num_frames, embeddings.shape
        frames = norm(self.cross_attention(embeddings, history.points(points), history.features, history.lidar2img,
                                           image_size, check_cameras=check_cameras, frames=T))
        return gtff(frames.reshape(T, B, K, D).transpose(0, 1))

    def forward(self, embeddings, raw, features, lidar2img, image_size, history=None, gtff=None,
                check_cameras: bool = True):
        points, g = None, None
        for op in self.order:
            if g is None and op != "ffn":
                g = decode(raw, self.pc_bounds, self.scale_range)  # when an op reads it (not after the last refine)
            if op == "cross_attention":
                points, _ = self.points(embeddings, g.means, g.scales, g.rotations)
                embeddings = self.attend(embeddings, points, features, lidar2img, image_size, history, gtff,
                                         check_cameras)
            elif op == "ffn":
                embeddings = self.norms[op](self.ffn(embeddings))
            elif op == "self_encoding":
                embeddings = self.norms[op](embeddings + self.self_encoding(embeddings, g.means.detach()))
            else:
                raw = self.refine(embeddings, raw, g.means)
                g = None
        return embeddings, raw, points


class SplatHead(RangeBounds, nn.Module):
    """Gaussians -> occupancy logits ``[B, S + 1, X, Y, Z]``: the S semantic channels splatted (additive mode,
    paper eq. 1, or GaussianFormer-2's probabilistic mode) and the empty class last.

    ``empty`` picks how the empty channel is made:

    * ``"logit"`` (default): one learnable logit shared by every voxel, initialised to ``empty_logit``.
    * ``"gaussian"``: GaussianFormer's ``with_empty`` head, one fixed scene-sized Gaussian (centre
      ``empty_mean``, axis-aligned ``empty_scale`` in metres, opacity 1) whose only semantic is the empty class,
      weighted by one learnable scalar (initialised to ``empty_logit``). Its field is computed in closed form,
      ``scalar * exp(-0.5 * sum(((x - mean) / scale)^2))`` at every voxel centre, inside the same support as the
      splatting kernel (the box of ``sigma`` standard deviations per axis), so it equals splatting that Gaussian
      without a kernel launch over the whole grid. Additive mode only.
    """

    EMPTY_MODES = ("logit", "gaussian")

    def __init__(self, grid: GridSpec, pc_range: Sequence[float], scale_range: Sequence[float], mode: str = "additive",
                 sigma: float = 3.0, empty_logit: float = 0.0, empty: str = "logit",
                 empty_mean: Sequence[float] = (0.0, 0.0, -1.0), empty_scale: Sequence[float] = (100.0, 100.0, 8.0)):
        super().__init__()
        if empty not in self.EMPTY_MODES:
            raise ValueError(f"empty must be one of {self.EMPTY_MODES}, got {empty!r}")
        if empty == "gaussian" and mode != "additive":
            raise ValueError("the empty Gaussian (empty='gaussian') is defined for additive splatting; "
                             "probabilistic mode takes empty='logit'")
        if len(empty_mean) != 3 or len(empty_scale) != 3 or min(empty_scale) <= 0:
            raise ValueError(f"empty_mean and empty_scale must be 3 numbers, scales > 0; "
                             f"got {empty_mean}, {empty_scale}")
        self.grid, self.pc_range, self.scale_range = grid, tuple(pc_range), tuple(scale_range)
        self.keep_bounds()
        self.mode, self.sigma = mode, sigma
        self.empty_mode = empty
        self.empty = nn.Parameter(torch.tensor(float(empty_logit)))
        if empty == "gaussian":
            u = (grid.centers().double() - torch.tensor(empty_mean, dtype=torch.float64)) / torch.tensor(
                empty_scale, dtype=torch.float64)
            inside = (u.abs() <= sigma).all(-1)  # the kernel's support box: |x_j - m_j| <= sigma * s_j
            field = torch.where(inside, torch.exp(-0.5 * u.square().sum(-1)), torch.zeros_like(u[..., 0]))
            self.register_buffer("empty_field", field.float(), persistent=False)

    def empty_channel(self, batch: int) -> torch.Tensor:
        """The empty class's logits, ``[batch, 1, X, Y, Z]``."""
        if self.empty_mode == "gaussian":
            return (self.empty * self.empty_field).expand(batch, 1, *self.empty_field.shape)
        return self.empty.expand(batch, 1, *self.grid.shape)

    def forward(self, raw: torch.Tensor) -> torch.Tensor:
        g = decode(raw, self.pc_bounds, self.scale_range)
        if self.mode == "additive":
            sem = splat_gaussians(g.means, g.scales, g.rotations, g.opacities, g.semantics, self.grid,
                                  sigma=self.sigma)
        else:
            occ, sem = splat_gaussians(g.means, g.scales, g.rotations, g.opacities, g.semantics.softmax(-1),
                                       self.grid, mode="probabilistic", sigma=self.sigma)
            sem = torch.log(sem.clamp_min(1e-6)) + torch.log(occ.clamp_min(1e-6))[:, None]
        # joined along the channels-last axis: the splat's outputs are channels-last views, so the logits stay one
        # (the loss's per-voxel rows are then contiguous, not a transposing copy on each side of the loss)
        empty = self.empty_channel(sem.shape[0]).to(sem.dtype)
        return torch.cat([sem.movedim(1, -1), empty.movedim(1, -1)], dim=-1).movedim(-1, 1)
