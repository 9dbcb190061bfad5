"""The registered torch custom op of the voxel ray caster (``stgs::raycast_voxels``) and its fake tensors: it
sizes the outputs and launches ``kernels.raycast_kernel``. Inputs arrive checked from ``op.render_voxels``.
"""

from __future__ import annotations

from typing import Sequence

import torch

from .. import _warp
from .._dispatch import registered_op
from . import kernels


@registered_op("stgs::raycast_voxels")
def _raycast(labels: torch.Tensor, inv_cams: torch.Tensor, num_cams: int, image_size: Sequence[int],
             origin: Sequence[float], voxel: float, shape: Sequence[int], empty_class: int,
             max_depth: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """labels [B, V] int32, inv_cams [B*N, 16] float32 -> depth, hit, face, cell, each [B*N, H*W]."""
    H, W = image_size
    images = inv_cams.shape[0]
    depth = torch.empty(images, H * W, dtype=torch.float32, device=labels.device)
    hit, face, cell = (torch.empty(images, H * W, dtype=torch.int32, device=labels.device) for _ in range(3))
    if images * H * W > 0:
        _warp.launch(kernels.raycast_kernel, images * H * W,
                     [labels, inv_cams, int(num_cams), int(H), int(W),
                      _warp.grid_arg(origin, voxel, shape, torch.float32), int(empty_class),
                      float(max_depth), 0, depth, hit, face, cell], like=labels, split="first")
    return depth, hit, face, cell


@_raycast.register_fake
def _(labels, inv_cams, num_cams, image_size, origin, voxel, shape, empty_class, max_depth):
    H, W = image_size
    n = inv_cams.shape[0]
    f = labels.new_empty(n, H * W, dtype=torch.float32)
    return f, labels.new_empty(n, H * W), labels.new_empty(n, H * W), labels.new_empty(n, H * W)
