"""GISA's reference points (paper eqs. 6-13): Gaussian-guided (GGA) and view-guided (VGA) offsets, fused by
the gated spatial feature aggregation (GSFA) into ``P = m + lambda dP^G + (1 - lambda) dP^V``.

Shapes: embeddings Q ``[B, K, D]``, means / scales ``[B, K, 3]``, rotations ``[B, K, 4]`` (w, x, y, z);
offsets and points ``[B, K, M, 3]`` in the LiDAR frame (metres).

Choices the paper leaves open: one offset predictor Phi (a linear layer, zero-initialised) gives
the learned offsets of both branches and the context offset ``dP^ctx = Phi(Q)`` (the paper writes the same
Phi in eqs. 6, 8 and 11); the GSFA gate is ``sigmoid(Linear([F_G, F_V, F_ctx]))`` with F_* per-point linear
projections of the three offsets to a latent of ``gate_dim`` channels.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from stgs_kernels import frame_offsets


def gga_pattern(num_points: int) -> torch.Tensor:
    """``[M, 3]`` local 3D grid of GGA: M = 9 is the centre and the 8 cube corners (+-1); M = n^3 a regular
    n x n x n grid over [-1, 1]^3."""
    if num_points == 9:
        corners = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=3)))
        return torch.cat([torch.zeros(1, 3), corners])
    n = round(num_points ** (1 / 3))
    if n ** 3 != num_points or n < 1:
        raise ValueError(f"GGA needs M = 9 or a cube n^3 points, got {num_points}")
    axis = torch.linspace(-1, 1, n) if n > 1 else torch.zeros(1)
    return torch.tensor(list(itertools.product(axis.tolist(), repeat=3)))


def vga_pattern(num_points: int) -> torch.Tensor:
    """``[M, 3]`` local 2D grid of VGA on the y-z plane (x = 0, along the viewing ray): rows x cols over
    [-1, 1]^2 with rows the largest divisor of M not above sqrt(M) (M = 9: a 3 x 3 grid)."""
    if num_points < 1:
        raise ValueError(f"VGA needs M >= 1 points, got {num_points}")
    rows = max(d for d in range(1, int(math.isqrt(num_points)) + 1) if num_points % d == 0)
    cols = num_points // rows
    ys = torch.linspace(-1, 1, cols) if cols > 1 else torch.zeros(1)
    zs = torch.linspace(-1, 1, rows) if rows > 1 else torch.zeros(1)
    return torch.tensor([(0.0, y, z) for z in zs.tolist() for y in ys.tolist()])


def azimuth_rotation(means: torch.Tensor) -> torch.Tensor:
    """``R^V(theta)`` of eq. 9, theta = azimuth of the mean: ``[..., 3] -> [..., 3, 3]``."""
    theta = torch.atan2(means[..., 1], means[..., 0])
    c, s = torch.cos(theta), torch.sin(theta)
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(*means.shape[:-1], 3, 3)


def rotate_scaled(local: torch.Tensor, scales: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """``R S p`` for local points ``[B, K, M, 3]`` of Gaussians with scales ``[B, K, 3]`` and rotations
    ``[B, K, 4]``: the Gaussian's frame to the LiDAR frame (offsets, not yet moved to the mean); one kernel
    (``stgs_kernels.frame_offsets``) where ``R @ (S p)`` in torch would take some 60 ops."""
    return frame_offsets(local, scales, rotations)


class GaussianGuidedOffsets(nn.Module):
    """GGA (eqs. 6-7): ``dP^G = R^G S^G (s^G P^{G_L} + Phi(Q))``."""

    def __init__(self, num_points: int = 9, init_scale: float = 1.0):
        super().__init__()
        self.register_buffer("pattern", gga_pattern(num_points), persistent=False)
        self.scale = nn.Parameter(torch.tensor(float(init_scale)))  # s^G

    def forward(self, learned: torch.Tensor, scales: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
        """learned ``[B, K, M, 3]`` = Phi(Q) -> ``[B, K, M, 3]``."""
        return rotate_scaled(self.scale * self.pattern + learned, scales, rotations)


class ViewGuidedOffsets(nn.Module):
    """VGA (eqs. 8-10): ``dP^V = R^V(theta) (s^V P^{V_L} + Phi(Q))``, theta the azimuth of the mean."""

    def __init__(self, num_points: int = 9, init_scale: float = 1.0):
        super().__init__()
        self.register_buffer("pattern", vga_pattern(num_points), persistent=False)
        self.scale = nn.Parameter(torch.tensor(float(init_scale)))  # s^V, metres

    def forward(self, learned: torch.Tensor, means: torch.Tensor) -> torch.Tensor:
        local = self.scale * self.pattern + learned
        R = azimuth_rotation(means)  # [B, K, 3, 3]
        return (local[..., None, :] * R[..., None, :, :]).sum(-1)


class GSFA(nn.Module):
    """Gated spatial feature aggregation (eqs. 11-12): a per-point gate between the GGA and VGA offsets."""

    def __init__(self, gate_dim: int = 32):
        super().__init__()
        self.proj_g = nn.Linear(3, gate_dim)
        self.proj_v = nn.Linear(3, gate_dim)
        self.proj_ctx = nn.Linear(3, gate_dim)
        self.gate = nn.Linear(3 * gate_dim, 1)

    def forward(self, d_g: torch.Tensor, d_v: torch.Tensor, d_ctx: torch.Tensor):
        """Offsets ``[B, K, M, 3]`` each -> (fused offset ``[B, K, M, 3]``, gate lambda_S ``[B, K, M]``)."""
        f = torch.cat([self.proj_g(d_g), self.proj_v(d_v), self.proj_ctx(d_ctx)], dim=-1)
        lam = torch.sigmoid(self.gate(f)).squeeze(-1)
        return lam[..., None] * d_g + (1 - lam[..., None]) * d_v, lam


GF_FIXED = 0.45  # GaussianFormer's fixed key points: the mean and +-0.45 scale along each local axis


class GaussianFormerKeyPoints(nn.Module):
    """The baseline's key points (GaussianFormer's ``SparseGaussian3DKeyPointsGenerator`` as configured for
    nuScenes): 7 fixed local points (the centre and ``+-0.45`` along each axis) and ``M - 7`` learnable ones,
    ``sigmoid(Linear(Q)) - 0.5`` in ``[-0.5, 0.5]^3``, all scaled by the Gaussian's S, rotated by its R and
    moved to its mean: ``P = m + R (S p_local)``. M = 9 gives GaussianFormer's 7 fixed + 2 learnable."""

    def __init__(self, embed_dims: int = 128, num_points: int = 9):
        super().__init__()
        if num_points < 7:
            raise ValueError(f"GaussianFormer's key points need M >= 7 (7 fixed + learnable), got {num_points}")
        fixed = torch.zeros(7, 3)
        for axis in range(3):
            fixed[1 + 2 * axis, axis], fixed[2 + 2 * axis, axis] = GF_FIXED, -GF_FIXED
        self.register_buffer("fixed", fixed, persistent=False)
        self.num_learnable = num_points - 7
        self.learnable = nn.Linear(embed_dims, 3 * self.num_learnable) if self.num_learnable else None
        if self.learnable is not None:
            nn.init.xavier_uniform_(self.learnable.weight)
            nn.init.zeros_(self.learnable.bias)

    def forward(self, queries, means, scales, rotations):
        B, K, _ = queries.shape
        local = self.fixed.expand(B, K, 7, 3)
        if self.learnable is not None:
            free = torch.sigmoid(self.learnable(queries).reshape(B, K, self.num_learnable, 3)) - 0.5
            local = torch.cat([local, free], dim=2)
        return means[..., None, :] + rotate_scaled(local, scales, rotations)


class ReferencePoints(nn.Module):
    """GISA's reference points ``P = m + dP`` (eq. 13) from the embeddings and the Gaussians.

    ``use_gga`` / ``use_vga`` switch a branch off for the ablations (with one branch the gate is not used;
    with neither, the baseline: :class:`GaussianFormerKeyPoints`, GaussianFormer's fixed + learnable key
    points)."""

    def __init__(self, embed_dims: int = 128, num_points: int = 9, gate_dim: int = 32, use_gga: bool = True,
                 use_vga: bool = True, gga_scale: float = 1.0, vga_scale: float = 1.0):
        super().__init__()
        self.num_points = num_points
        self.offsets = None
        if use_gga or use_vga:
            self.offsets = nn.Linear(embed_dims, num_points * 3)  # Phi
            nn.init.zeros_(self.offsets.weight)
            nn.init.zeros_(self.offsets.bias)
        self.gga = GaussianGuidedOffsets(num_points, gga_scale) if use_gga else None
        self.vga = ViewGuidedOffsets(num_points, vga_scale) if use_vga else None
        self.gsfa = GSFA(gate_dim) if use_gga and use_vga else None
        self.baseline = GaussianFormerKeyPoints(embed_dims, num_points) if not (use_gga or use_vga) else None

    def forward(self, queries: torch.Tensor, means: torch.Tensor, scales: torch.Tensor, rotations: torch.Tensor):
        """-> points ``[B, K, M, 3]`` and the gate ``[B, K, M]`` (None unless both branches are on)."""
        B, K, _ = queries.shape
        if self.baseline is not None:
            return self.baseline(queries, means, scales, rotations), None
        ctx = self.offsets(queries).reshape(B, K, self.num_points, 3)
        d_g = self.gga(ctx, scales, rotations) if self.gga is not None else None
        d_v = self.vga(ctx, means) if self.vga is not None else None
        if self.gsfa is None:
            return means[..., None, :] + (d_g if d_g is not None else d_v), None
        fused, lam = self.gsfa(d_g, d_v, ctx)
        return means[..., None, :] + fused, lam
