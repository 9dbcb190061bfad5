"""Render labelled voxel grids from cameras (the synthetic world's cameras and the occupancy pictures).

Public: :func:`render_voxels`, around the registered op of ``custom_ops.py``. Forward only (rendering is data
generation and visualisation).
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch

from .._checks import check_image_size
from ..grid import GridSpec
from . import custom_ops as ops

# a colour per class of the 18-class convention (others .. vegetation, empty), RGB in [0, 1]
DEFAULT_PALETTE = (
    (0.0, 0.0, 0.0), (1.0, 0.47, 0.2), (1.0, 0.75, 0.8), (1.0, 1.0, 0.0), (0.0, 0.59, 0.96), (0.0, 1.0, 1.0),
    (0.78, 0.71, 0.0), (1.0, 0.0, 0.0), (1.0, 0.94, 0.59), (0.53, 0.24, 0.12), (0.5, 0.24, 1.0),
    (0.55, 0.55, 0.55), (0.67, 0.0, 0.29), (0.29, 0.0, 0.29), (0.59, 0.94, 0.31), (0.9, 0.9, 0.98),
    (0.0, 0.69, 0.0), (1.0, 1.0, 1.0),
)
SKY = (0.62, 0.74, 0.86)


def _texture(cell: torch.Tensor) -> torch.Tensor:
    """A fixed pseudo-random brightness in [0.9, 1.1] per voxel, so that surfaces carry texture."""
    h = (cell.long() * 2654435761) % 4294967296
    h = (h ^ (h >> 13)) * 1274126177 % 4294967296
    return 0.9 + 0.2 * (h % 1024).float() / 1023.0


def render_voxels(labels: torch.Tensor, grid: GridSpec, lidar2img: torch.Tensor, image_size: Sequence[int], *,
                  palette: Optional[Sequence[Sequence[float]]] = None, empty_class: int = 17,
                  max_depth: float = 300.0, fog: float = 150.0) -> dict:
    """Ray-cast labelled voxels into every camera.

    Args:
        labels: ``[B, X, Y, Z]`` integer classes on ``grid``; ``empty_class`` voxels are transparent.
        grid: the :class:`~stgs_kernels.GridSpec` of ``labels``.
        lidar2img: ``[B, N, 4, 4]`` cameras (pixel centres at +0.5, as the sampling ops).
        image_size: ``(H, W)``.
        palette: ``[C, 3]`` RGB per class (default: one colour per class of the 18-class convention).
        empty_class: the class that is transparent (default 17, the empty class).
        max_depth: rays stop at this camera depth.
        fog: distance scale of the blend into the sky colour.

    Returns a dict: ``image [B, N, 3, H, W]`` in [0, 1] (class colour x face shading x per-voxel texture,
    fogged; sky where nothing is hit), ``depth [B, N, H, W]`` (camera depth of the first hit, 0 for none),
    ``label [B, N, H, W]`` (class of the first hit, -1 for none) and ``face [B, N, H, W]`` (0/1/2: the axis
    of the face the ray entered through; -1 for none or a camera inside an occupied voxel).
    """
    if not isinstance(grid, GridSpec):
        raise TypeError(f"grid must be a GridSpec, got {type(grid).__name__}")
    if not isinstance(labels, torch.Tensor) or labels.is_floating_point() or labels.dim() != 4:
        raise ValueError("labels must be an integer tensor [B, X, Y, Z]")
    if tuple(labels.shape[1:]) != tuple(grid.shape):
        raise ValueError(f"labels cover {tuple(labels.shape[1:])} but the grid is {tuple(grid.shape)}")
    if lidar2img.dim() != 4 or tuple(lidar2img.shape[-2:]) != (4, 4) or lidar2img.shape[0] != labels.shape[0]:
        raise ValueError(f"lidar2img must have shape [B, N, 4, 4] with B = {labels.shape[0]}, "
                         f"got {tuple(lidar2img.shape)}")
    H, W = check_image_size(image_size)
    B, N = lidar2img.shape[:2]
    inv = torch.linalg.inv(lidar2img.detach().double()).float().reshape(B * N, 16).contiguous()
    lab = labels.to(torch.int32).reshape(B, -1).contiguous()
    depth, hit, face, cell = ops._raycast(lab, inv.to(labels.device), N, [H, W], list(grid.origin), grid.voxel_size,
                                      list(grid.shape), int(empty_class), float(max_depth))
    pal = torch.tensor(palette or DEFAULT_PALETTE, dtype=torch.float32, device=labels.device)
    sky = torch.tensor(SKY, dtype=torch.float32, device=labels.device)
    seen = hit >= 0
    colour = pal[hit.clamp_min(0).long()]
    shade = torch.tensor([0.72, 0.86, 1.0, 0.95], device=labels.device)[face.long().clamp(-1, 2)]  # -1 -> last
    colour = colour * (shade * _texture(cell))[..., None]
    mix = torch.exp(-depth / fog)[..., None]
    colour = torch.where(seen[..., None], colour * mix + sky * (1 - mix), sky.expand_as(colour)).clamp(0, 1)
    image = colour.reshape(B, N, H, W, 3).permute(0, 1, 4, 2, 3)
    return {"image": image, "depth": depth.reshape(B, N, H, W), "label": hit.reshape(B, N, H, W).long(),
            "face": face.reshape(B, N, H, W).long()}
