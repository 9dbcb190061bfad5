"""Deformable cross-attention of GISA (eq. 4): Gaussian embeddings read multi-camera multi-scale image
features at their reference points through the fused sampling kernel.

Weights come from the embedding plus a camera embedding of each lidar2img (as GaussianFormer's
``use_camera_embed``), softmaxed per channel group over (points x cameras x levels) with the samples no
camera sees masked out; a query whose samples are all invisible reads nothing (zero weights).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from torch import nn

from stgs_kernels import project_points, sample_multiview
from stgs_kernels.sampling import flatten_levels

from .gatf import align_points


class FlatFeatures(NamedTuple):
    """One frame's feature pyramid flattened once (``[B, N, sum H_l W_l, D]`` + level shapes), so that every
    attention call that reads the frame skips the layout copy."""

    flat: torch.Tensor
    shapes: list

    @property
    def num_levels(self) -> int:
        return len(self.shapes)

    @staticmethod
    def of(levels: Sequence[torch.Tensor]) -> "FlatFeatures":
        flat, shapes = flatten_levels(list(levels))
        return FlatFeatures(flat, shapes)


class Frames(NamedTuple):
    """A clip's T frames for the temporal fusion, stacked frame-major so that one attention call reads them all:
    ``features`` (:class:`FlatFeatures` of ``[T * B, N, S, D]``, frame t of batch item b at row ``t * B + b``),
    ``lidar2img [T * B, N, 4, 4]`` in the same order and ``transforms [T - 1, B, 4, 4]`` from the current frame's
    LiDAR frame into each history frame's; frames oldest first, the current frame last."""

    features: FlatFeatures
    lidar2img: torch.Tensor
    transforms: torch.Tensor

    @property
    def num_frames(self) -> int:
        return self.transforms.shape[0] + 1

    @staticmethod
    def of(levels: Sequence[torch.Tensor], lidar2img: torch.Tensor, transforms: torch.Tensor) -> "Frames":
        """From the model's levels (``[B, T, N, D, h, w]`` each), ``lidar2img [B, T, N, 4, 4]`` and the
        current-to-frame ``transforms [B, T, 4, 4]``: the levels flattened into one tensor (one copy, as one
        frame's :meth:`FlatFeatures.of`)."""
        flat = torch.cat([f.transpose(0, 1).flatten(4).transpose(-1, -2) for f in levels], dim=3)  # [T, B, N, S, D]
        features = FlatFeatures(flat.flatten(0, 1), [tuple(f.shape[-2:]) for f in levels])
        return Frames(features, lidar2img.transpose(0, 1).flatten(0, 1), transforms.transpose(0, 1)[:-1])

    def current(self) -> FlatFeatures:
        """The current frame's features, ``[B, N, S, D]`` (a contiguous slice, no copy)."""
        B = self.transforms.shape[1]
        return FlatFeatures(self.features.flat[-B:], self.features.shapes)

    def points(self, points: torch.Tensor) -> torch.Tensor:
        """The current frame's points ``[B, K, M, 3]`` moved into every frame (eq. 14), ``[T * B, K, M, 3]`` in
        the frames' order (the current frame's as they are)."""
        H, B = self.transforms.shape[:2]
        moved = align_points(points.expand(H, *points.shape).reshape(H * B, *points.shape[1:]),
                             self.transforms.reshape(H * B, 4, 4))
        return torch.cat([moved, points], dim=0)


def masked_group_softmax(logits: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """logits ``[B, K, M, N, L, G]``, visible ``[B, K, M, N]`` -> weights of the same shape, summing to 1 over
    (M, N, L) per (query, group) among visible samples, 0 elsewhere (all 0 when nothing is visible).

    The softmax runs over the second-to-last axis of a ``[B, K, M * N * L, G]`` view, so a contiguous
    ``logits`` is never permuted or copied, and the weights come out contiguous, as ``sample_multiview`` reads
    them."""
    B, K, M, N, L, G = logits.shape
    x = logits.masked_fill(~visible[..., None, None], float("-inf"))
    w = torch.softmax(x.reshape(B, K, M * N * L, G), dim=2)  # NaN where a query sees nothing (all -inf) ...
    seen = visible.reshape(B, K, M * N).any(-1)
    # ... which gets zeros (NaN logits of a query that sees something stay NaN: bad input is not hidden)
    return torch.where(seen[:, :, None, None], w, w.new_zeros(())).reshape(B, K, M, N, L, G)


class GaussianCrossAttention(nn.Module):
    """``Q_hat = Q + proj(sample_multiview(features, P, softmax weights))`` (deformable cross-attention).

    forward(queries ``[B, K, D]``, points ``[B, K, M, 3]``, features (list of ``[B, N, D, H_l, W_l]``, or
    :class:`FlatFeatures`),
    lidar2img ``[B, N, 4, 4]``, image_size ``(H, W)``) -> ``[B, K, D]``. With ``frames=T`` the same queries read T
    frames in one call: points ``[T * B, K, M, 3]``, features (:class:`FlatFeatures` ``[T * B, N, S, D]``) and
    lidar2img ``[T * B, N, 4, 4]`` frame-major (:class:`Frames`' order) -> ``[T * B, K, D]``, frame t's rows what
    a call on that frame alone gives.
    """

    def __init__(self, embed_dims: int = 128, num_groups: int = 4, num_levels: int = 4, num_points: int = 9,
                 use_camera_embed: bool = True, dropout: float = 0.0):
        super().__init__()
        if embed_dims % num_groups:
            raise ValueError(f"embed_dims {embed_dims} must be divisible by num_groups {num_groups}")
        self.D, self.G, self.L, self.M = embed_dims, num_groups, num_levels, num_points
        self.camera_encoder = nn.Sequential(nn.Linear(12, embed_dims), nn.ReLU(inplace=True),
                                            nn.Linear(embed_dims, embed_dims), nn.LayerNorm(embed_dims)) \
            if use_camera_embed else None
        self.weights_fc = nn.Linear(embed_dims, num_points * num_levels * num_groups)
        nn.init.zeros_(self.weights_fc.weight)
        nn.init.zeros_(self.weights_fc.bias)
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.drop = nn.Dropout(dropout)

    def forward(self, queries: torch.Tensor, points: torch.Tensor, features: Sequence[torch.Tensor],
                lidar2img: torch.Tensor, image_size, check_cameras: bool = True, frames: int = 1) -> torch.Tensor:
        B, K, _ = queries.shape
        N = lidar2img.shape[1]
        if frames < 1 or points.shape[0] != frames * B or lidar2img.shape[0] != frames * B:
            raise ValueError(f"points and lidar2img must hold frames * B = {frames} * {B} rows, got "
                             f"{points.shape[0]} and {lidar2img.shape[0]}")
        flat = isinstance(features, FlatFeatures)
        if (features.num_levels if flat else len(features)) != self.L:
            raise ValueError(f"expected {self.L} feature levels, got "
                             f"{features.num_levels if flat else len(features)}")
        if points.shape[2] != self.M:
            raise ValueError(f"expected {self.M} reference points per Gaussian, got {points.shape[2]}")
        M, L, G = self.M, self.L, self.G
        # the weights of fc(query + camera embedding), the fc being linear: fc(query) per query (once for all
        # frames, which share the queries) plus W @ camera embedding per frame and camera, summed with broadcasting
        # straight into the [T * B, K, M, N, L, G] layout (rather than the fc over all (query, camera) rows and a
        # permuted copy of its output)
        per_query = self.weights_fc(queries).reshape(1, B, K, M, 1, L, G)
        if self.camera_encoder is not None:
            cam = self.camera_encoder(lidar2img[:, :, :3].reshape(frames * B, N, 12).to(queries.dtype))
            per_cam = nn.functional.linear(cam, self.weights_fc.weight).reshape(frames, B, 1, N, M, L, G)
            # [T, B, 1, M, N, L, G], small: the sum comes out contiguous
            per_cam = per_cam.transpose(3, 4).contiguous()
            logits = (per_query + per_cam).reshape(frames * B, K, M, N, L, G)
        else:
            logits = per_query.expand(frames, B, K, M, N, L, G).flatten(0, 1)
        _, visible = project_points(points, lidar2img, image_size, check_cameras=check_cameras)
        weights = masked_group_softmax(logits, visible)
        if flat:
            sampled = sample_multiview(features.flat, points, lidar2img, image_size, weights,
                                       spatial_shapes=features.shapes, check_cameras=False)
        else:
            sampled = sample_multiview(list(features), points, lidar2img, image_size, weights, check_cameras=False)
        out = self.drop(self.output_proj(sampled))
        if frames == 1:
            return queries + out
        return (queries + out.reshape(frames, B, K, -1)).reshape(frames * B, K, -1)
