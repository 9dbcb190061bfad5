"""Pure-torch twins of the sampling ops, built on ``grid_sample``: clear rather than fast (used by tests).

They materialise every per-sample tensor ([B, Q, P, N, ...]) and one grid_sample output per level.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from ..constants import DEPTH_EPS


def project_points(points: torch.Tensor, lidar2img: torch.Tensor, image_size: Sequence[int],
                   depth_eps: float = DEPTH_EPS):
    """``points [B, Q, P, 3]``, ``lidar2img [B, N, 4, 4]`` -> ``(pixels [B, Q, P, N, 2], visible [B, Q, P, N])``.

    pixels = (u, v) = (p_0, p_1) / max(p_2, eps) with p = lidar2img @ (x, y, z, 1); visible where p_2 > eps
    and 0 < u / W < 1 and 0 < v / H < 1 (strictly, as Sparse4D and GaussianFormer)."""
    H, W = image_size
    m = lidar2img[:, None, None]  # [B, 1, 1, N, 4, 4]
    x = points[:, :, :, None, :]  # [B, Q, P, 1, 3]
    p = (m[..., :3, :3] @ x[..., None]).squeeze(-1) + m[..., :3, 3]  # [B, Q, P, N, 3]
    d = p[..., 2]
    pixels = p[..., :2] / d.clamp_min(depth_eps)[..., None]
    xn, yn = _normalised(p, W, H)
    visible = (d > depth_eps) & _inside(xn, yn)
    return pixels, visible


def _normalised(p: torch.Tensor, W: float, H: float):
    # the kernels compute (p_0 / d) * (1 / W); the same order here keeps border decisions identical
    d = p[..., 2]
    return p[..., 0] / d * (1.0 / W), p[..., 1] / d * (1.0 / H)


def _inside(xn: torch.Tensor, yn: torch.Tensor) -> torch.Tensor:
    return (xn > 0) & (xn < 1) & (yn > 0) & (yn < 1)


def sample_at(levels: list[torch.Tensor], xn: torch.Tensor, yn: torch.Tensor, visible: torch.Tensor,
              weights: torch.Tensor) -> torch.Tensor:
    """Weighted bilinear samples summed over points, cameras and levels.

    levels: ``[B, N, C, H_l, W_l]`` each; xn, yn, visible: ``[B, Q, P, N]`` normalised locations;
    weights ``[B, Q, P, N, L, G]``. Returns ``[B, Q, C]``."""
    B, Q, P, N = visible.shape
    C = levels[0].shape[2]
    G = weights.shape[-1]
    grid = torch.stack([2 * xn - 1, 2 * yn - 1], dim=-1)
    grid = torch.where(visible[..., None], grid, torch.full_like(grid, -4.0))  # far outside: zeros
    grid = grid.permute(0, 3, 1, 2, 4).reshape(B * N, Q * P, 1, 2)
    out = 0
    for level, feat in enumerate(levels):
        Hl, Wl = feat.shape[-2:]
        s = F.grid_sample(feat.reshape(B * N, C, Hl, Wl), grid, mode="bilinear", padding_mode="zeros",
                          align_corners=False)  # [B*N, C, Q*P, 1]
        s = s.reshape(B, N, C, Q, P).permute(0, 3, 4, 1, 2)  # [B, Q, P, N, C]
        w = weights[..., level, :].repeat_interleave(C // G, dim=-1)  # [B, Q, P, N, C]
        out = out + torch.where(visible[..., None], w * s, torch.zeros_like(s)).sum(dim=(2, 3))
    return out


def sample_multiview(levels: list[torch.Tensor], points: torch.Tensor, lidar2img: torch.Tensor,
                     image_size: Sequence[int], weights: torch.Tensor, depth_eps: float = DEPTH_EPS) -> torch.Tensor:
    """Reference of :func:`stgs_kernels.sample_multiview` with features given per level."""
    H, W = image_size
    m = lidar2img[:, None, None]
    p = (m[..., :3, :3] @ points[:, :, :, None, :, None]).squeeze(-1) + m[..., :3, 3]
    xn, yn = _normalised(p, W, H)
    visible = (p[..., 2] > depth_eps) & _inside(xn, yn)
    return sample_at(levels, xn, yn, visible, weights)


def deformable_aggregation(mc_ms_feat: torch.Tensor, spatial_shape, scale_start_index, sampling_location: torch.Tensor,
                           weights: torch.Tensor) -> torch.Tensor:
    """Sparse4D's documented semantics: ``mc_ms_feat [bs, N, sum HW, C]``, ``sampling_location
    [bs, P, N, 2]`` normalised, ``weights [bs, P, N, L, G]`` -> ``[bs, P, C]``; a (point, camera) counts only
    where 0 < u < 1 and 0 < v < 1."""
    shapes = [tuple(int(v) for v in hw) for hw in torch.as_tensor(spatial_shape).tolist()]
    starts = torch.as_tensor(scale_start_index).tolist()
    bs, N, S, C = mc_ms_feat.shape
    levels = [mc_ms_feat[:, :, s:s + h * w].permute(0, 1, 3, 2).reshape(bs, N, C, h, w)
              for s, (h, w) in zip(starts, shapes)]
    xn = sampling_location[..., 0][:, :, None]  # [bs, P, 1, N] as Q = P, one point per query
    yn = sampling_location[..., 1][:, :, None]
    visible = torch.isfinite(xn) & torch.isfinite(yn) & _inside(xn, yn)
    return sample_at(levels, xn, yn, visible, weights[:, :, None])


def _spread_bits(x: torch.Tensor) -> torch.Tensor:
    """The 10 low bits of ``x`` (int64) spread to every third bit (bit k -> bit 3k)."""
    x = x & 0x3FF
    x = (x | (x << 16)) & 0x30000FF
    x = (x | (x << 8)) & 0x300F00F
    x = (x | (x << 4)) & 0x30C30C3
    return (x | (x << 2)) & 0x9249249


def query_keys(centres: torch.Tensor, lo: torch.Tensor, span: torch.Tensor) -> torch.Tensor:
    """``stgs::query_keys``: ``centres [B, Q, 3]``, ``lo, span [B, 3]`` -> int64 ``[B * Q]``, batch << 30 plus the
    Z-order index of the cells ``trunc((c - lo) / span * 1023)`` (clamped to 0 .. 1023), axis a's bits at 3k + a."""
    B, Q, _ = centres.shape
    cell = ((centres - lo[:, None]) / span[:, None] * 1023).long().clamp(0, 1023)
    key = sum(_spread_bits(cell[..., a]) << a for a in range(3))
    return (key + (torch.arange(B, device=centres.device)[:, None] << 30)).reshape(-1)
