"""Pure-torch modulated deformable 2D convolution: slow, obviously right, differentiable by autograd (the
coordinate gradient flows through the bilinear fractions; ``floor`` has none). The tests compare the Warp op
against it and against ``torchvision.ops.deform_conv2d``."""

from __future__ import annotations

from typing import Optional

import torch


def _pair(v) -> tuple:
    return (int(v), int(v)) if isinstance(v, int) else (int(v[0]), int(v[1]))


def deform_conv2d_reference(input: torch.Tensor, offset: torch.Tensor, weight: torch.Tensor,
                            bias: Optional[torch.Tensor] = None, stride=1, padding=0, dilation=1,
                            mask: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Same arguments, layouts and result as :func:`stgs_kernels.deform_conv2d`, computed in the inputs' dtype."""
    (sh, sw), (ph, pw), (dh, dw) = _pair(stride), _pair(padding), _pair(dilation)
    B, C, H, W = input.shape
    Cout, Cg_in, kh, kw = weight.shape
    groups, K = C // Cg_in, kh * kw
    Ho, Wo = offset.shape[-2:]
    G = offset.shape[1] // (2 * K)
    dt, dev = input.dtype, input.device
    off = offset.to(dt).reshape(B, G, K, 2, Ho, Wo)
    ki = torch.arange(kh, device=dev).repeat_interleave(kw)
    kj = torch.arange(kw, device=dev).repeat(kh)
    base_y = (torch.arange(Ho, device=dev) * sh - ph)[None, :, None] + (ki * dh)[:, None, None]  # [K, Ho, 1]
    base_x = (torch.arange(Wo, device=dev) * sw - pw)[None, None, :] + (kj * dw)[:, None, None]  # [K, 1, Wo]
    y = base_y.to(dt) + off[:, :, :, 0]  # [B, G, K, Ho, Wo]
    x = base_x.to(dt) + off[:, :, :, 1]
    inside = (y > -1) & (y < H) & (x > -1) & (x < W)
    y0, x0 = torch.floor(y), torch.floor(x)
    ly, lx = y - y0, x - x0
    feats = input.reshape(B, G, C // G, H * W)
    taps = K * Ho * Wo
    cols = 0
    for dy, dx, w in ((0, 0, (1 - ly) * (1 - lx)), (0, 1, (1 - ly) * lx), (1, 0, ly * (1 - lx)), (1, 1, ly * lx)):
        yy, xx = y0.long() * inside + dy, x0.long() * inside + dx
        valid = inside & (yy >= 0) & (yy < H) & (xx >= 0) & (xx < W)
        index = (yy.clamp(0, H - 1) * W + xx.clamp(0, W - 1)).reshape(B, G, 1, taps).expand(-1, -1, C // G, -1)
        cols = cols + torch.gather(feats, 3, index) * torch.where(valid, w, 0).reshape(B, G, 1, taps)
    if mask is not None:
        cols = cols * mask.to(dt).reshape(B, G, 1, taps)
    cols = cols.reshape(B, groups, Cg_in * K, Ho * Wo)
    out = torch.matmul(weight.reshape(groups, Cout // groups, Cg_in * K), cols).reshape(B, Cout, Ho, Wo)
    return out if bias is None else out + bias.reshape(1, Cout, 1, 1)
