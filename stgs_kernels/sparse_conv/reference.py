"""Dense-grid torch twin of the Gaussian submanifold convolution: scatter, ``conv3d``, gather (clear, slow)."""

from __future__ import annotations

from typing import Optional, Sequence

import torch
import torch.nn.functional as F


def voxel_coords(means: torch.Tensor, grid_size, pc_range: Sequence[float]):
    """``[B, K, 3]`` integer voxel coordinates, a ``[B, K]`` mask of Gaussians inside the grid, and the shape."""
    size = torch.as_tensor(grid_size if not isinstance(grid_size, (int, float)) else [grid_size] * 3,
                           dtype=means.dtype, device=means.device)
    lo = torch.as_tensor(pc_range[:3], dtype=means.dtype, device=means.device)
    hi = torch.as_tensor(pc_range[3:], dtype=means.dtype, device=means.device)
    shape = [int((float(h) - float(a)) / float(s) + 1e-6) for a, h, s in zip(lo.tolist(), hi.tolist(), size.tolist())]
    f = torch.floor((means - lo) / size)
    inside = torch.isfinite(f).all(-1) & (f >= 0).all(-1) & (f < torch.tensor(shape, device=f.device)).all(-1)
    return torch.where(inside[..., None], f, torch.zeros_like(f)).long(), inside, shape


def submanifold_conv3d(features: torch.Tensor, means: torch.Tensor, weight: torch.Tensor, grid_size,
                       pc_range: Sequence[float], bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    """features ``[B, K, C_in]``, weight ``[k^3, C_in, C_out]`` -> ``[B, K, C_out]`` (see the fast op)."""
    B, K, C_in = features.shape
    k = round(weight.shape[0] ** (1 / 3))
    assert k ** 3 == weight.shape[0]
    C_out = weight.shape[2]
    v, inside, (X, Y, Z) = voxel_coords(means, grid_size, pc_range)
    dense = features.new_zeros(B, X, Y, Z, C_in)
    b = torch.arange(B, device=features.device)[:, None].expand(B, K)
    f = torch.where(inside[..., None], features, torch.zeros_like(features))
    dense = dense.index_put((b, v[..., 0], v[..., 1], v[..., 2]), f, accumulate=True)
    w = weight.reshape(k, k, k, C_in, C_out).permute(4, 3, 0, 1, 2)  # [C_out, C_in, kx, ky, kz]
    out = F.conv3d(dense.permute(0, 4, 1, 2, 3), w, padding=(k - 1) // 2)  # [B, C_out, X, Y, Z]
    out = out.permute(0, 2, 3, 4, 1)[b, v[..., 0], v[..., 1], v[..., 2]]
    if bias is not None:
        out = out + bias
    return torch.where(inside[..., None], out, torch.zeros_like(out))


