"""Drop-in replacements for GaussianFormer's and GaussianFormer-2's ``LocalAggregator``.

Same constructors and forward signatures, computed by :func:`stgs_kernels.splat_gaussians_cov` with
GaussianFormer's cube support, on CPU or CUDA, without their limits: any batch size (``pts [B, N, 3]``),
any channel count, Gaussians partly outside the grid. Outputs take the semantics' dtype (float16 / bfloat16
semantics: sums in float32, rounded once). Swap the import::

    # from model.head.localagg.local_aggregate import LocalAggregator
    from stgs_kernels.compat.gaussianformer import LocalAggregator

Behaviour carried over from GaussianFormer (facts of its public code, reimplemented here): ``cov3D`` is
the *inverse* covariance ``[.., 3, 3]`` (the head inverts before calling); a Gaussian touches the cube of
``radii = ceil(max(scales) * scale_multiplier / grid_size)`` voxels around its mean's voxel; scales carry
no gradient (they only size the support); only the upper triangle of ``cov3D`` is read (GaussianFormer flattens
it to entries ``[0, 4, 8, 1, 5, 2]``), so each off-diagonal term's whole gradient lands in the upper triangle
and the lower one gets zeros, as from GaussianFormer's op. ``pts`` must be voxel centres of the grid (``pc_min``,
``grid_size``, ``H x W x D``), as in GaussianFormer's head, in any order and number; the outputs are the splatted
grid read at their voxels. The points are checked on every call (nothing is kept between calls): on the CPU, points
outside the grid or off the centres raise ``ValueError``; on CUDA, where that check would wait for the GPU, a point
outside the grid reads 0 and one off the centres reads the voxel holding it.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn

from .._checks import bounded_cache
from ..grid import GridSpec
from ..splat.op import splat_cov_rows

_FALLBACK_ROWS: dict = {}


def _fallback_row(C: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """GaussianFormer-2's semantics where no Gaussian counts: ``1 / (C - 1)`` for the first C - 1 classes, 0 for
    the last (empty); made once per (C, dtype, device)."""
    def make():
        row = torch.full((C,), 1.0 / max(C - 1, 1), dtype=dtype, device=device)
        row[-1] = 0.0
        return row
    return bounded_cache(_FALLBACK_ROWS, (C, dtype, str(device)), make)


def _batched(t: torch.Tensor, rank: int) -> torch.Tensor:
    return t.unsqueeze(0) if t.dim() == rank - 1 else t




class _Aggregator(nn.Module):
    def __init__(self, scale_multiplier: float, H: int, W: int, D: int, pc_min: Sequence[float], grid_size: float,
                 radii_min: int):
        super().__init__()
        self.scale_multiplier = float(scale_multiplier)
        self.H, self.W, self.D = int(H), int(W), int(D)
        self.grid_size = float(grid_size)
        self.radii_min = int(radii_min)
        self.register_buffer("pc_min", torch.tensor(pc_min, dtype=torch.float).unsqueeze(0))
        self.grid = GridSpec(origin=tuple(float(v) for v in pc_min), voxel_size=self.grid_size,
                             shape=(self.H, self.W, self.D))

    def _check_points(self, pts: torch.Tensor) -> None:
        """The query points checked on every call (nothing is kept between calls): they must not need a gradient,
        and on the CPU they must be voxel centres of the grid (``ValueError`` otherwise). On CUDA, where reading
        that back would wait for the GPU, a point outside the grid reads 0 and one off the centres reads the voxel
        holding it (the splat is read at the points inside its op)."""
        if pts.requires_grad:
            raise ValueError("pts must not require grad (the voxel centres are fixed)")
        if pts.device.type != "cpu":
            return
        origin = self.pc_min.to(pts)
        cell = ((pts - origin) / self.grid_size).floor()
        bounds = torch.tensor([self.H, self.W, self.D], dtype=pts.dtype)
        if not bool(((cell >= 0) & (cell < bounds)).all()):
            raise ValueError("pts lie outside the grid given by pc_min, grid_size and H x W x D")
        if bool(((pts - origin - (cell + 0.5) * self.grid_size).abs() > 1e-3 * self.grid_size).any()):
            raise ValueError("pts must be voxel centres of the grid (pc_min + (index + 0.5) * grid_size)")

    def _inputs(self, pts, means3D, opacities, semantics, scales, cov3D):
        pts = _batched(pts, 3)
        means3D = _batched(means3D, 3)
        semantics = _batched(semantics, 3)
        scales = _batched(scales, 3)
        cov3D = _batched(cov3D, 4)
        if opacities.dim() == means3D.dim() and opacities.shape[-1] == 1:
            opacities = opacities.squeeze(-1)  # a view each way (select's backward would zero a copy)
        opacities = _batched(opacities, 2)
        if pts.dim() != 3 or pts.shape[-1] != 3:
            raise ValueError(f"pts must have shape [N, 3] or [B, N, 3], got {tuple(pts.shape)}")
        if means3D.dim() != 3 or means3D.shape[-1] != 3:
            raise ValueError(f"means3D must have shape [K, 3] or [B, K, 3], got {tuple(means3D.shape)}")
        B, K = means3D.shape[:2]
        # the trailing dimensions each argument must have (None: any channel count)
        for name, t, tail in (("semantics", semantics, (None,)), ("scales", scales, (3,)), ("cov3D", cov3D, (3, 3))):
            shape = tuple(t.shape)
            if len(shape) != 2 + len(tail) or shape[:2] != (B, K) or any(w not in (None, s)
                                                                         for w, s in zip(tail, shape[2:])):
                want = ", ".join("C" if w is None else str(w) for w in tail)
                raise ValueError(f"{name} must have shape [B, K, {want}] with (B, K) = {(B, K)} of means3D, "
                                 f"got {shape}")
        if pts.shape[0] != means3D.shape[0]:
            raise ValueError(f"pts has batch size {pts.shape[0]} but means3D has {means3D.shape[0]}")
        # the splat takes the largest scale, and reads cov3D's upper triangle inside its op
        return pts, means3D, opacities, semantics, scales.detach(), cov3D


class LocalAggregator(_Aggregator):
    """GaussianFormer's additive ``LocalAggregator(scale_multiplier, H, W, D, pc_min, grid_size)``.

    ``forward(pts [B, N, 3], means3D [B, K, 3], opacities [B, K] or [B, K, 1], semantics [B, K, C],
    scales [B, K, 3], cov3D [B, K, 3, 3] inverse covariance)`` -> logits ``[N, C]`` when B == 1 (as
    GaussianFormer), ``[B, N, C]`` otherwise; ``logits[n] = sum_k a_k g_k(pts[n]) semantics[k]``.
    """

    def __init__(self, scale_multiplier, H, W, D, pc_min, grid_size, inv_softmax=False):
        if inv_softmax:
            raise ValueError("inv_softmax=True is not supported (GaussianFormer asserts it is False too)")
        super().__init__(scale_multiplier, H, W, D, pc_min, grid_size, radii_min=1)

    def forward(self, pts, means3D, opacities, semantics, scales, cov3D):
        single = pts.dim() == 2 or pts.shape[0] == 1
        pts, means3D, opacities, semantics, scales, cov3D = self._inputs(
            pts, means3D, opacities, semantics, scales, cov3D)
        self._check_points(pts)
        rows = splat_cov_rows(means3D, cov3D, opacities, semantics, self.grid, mode="additive", support="cube",
                              sigma=self.scale_multiplier, max_scales=scales, min_cube_radius=self.radii_min,
                              query=pts, upper_triangle=True)
        # (in the semantics' dtype already: half semantics are read and the results written as stored)
        # squeeze, not out[0]: its backward is a view of the gradient, where select's zeroes a [1, N, C] copy
        return rows.squeeze(0) if single else rows


class ProbLocalAggregator(_Aggregator):
    """GaussianFormer-2's probabilistic ``LocalAggregator(scale_multiplier, H, W, D, pc_min, grid_size,
    radii_min=1)``.

    ``forward(pts, means3D, opas, semantics, scales, cov3D)`` -> ``(logits [N, C], bin_logits [N],
    density [N])`` (a leading B for B > 1): ``logits = sum_k p_k c_k / sum_k p_k`` with
    ``p_k = a_k g_k (2 pi)^-3/2 |cov3D_k|^1/2`` (GaussianFormer-2 sets the first C - 1 channels to
    1 / (C - 1) and the last to 0 where ``sum_k p_k <= 1e-9``, and so does this), ``bin_logits =
    1 - prod_k (1 - g_k)`` (opacity left out, as GaussianFormer-2), ``density = sum_k g_k``.
    """

    def __init__(self, scale_multiplier, H, W, D, pc_min, grid_size, radii_min=1):
        super().__init__(scale_multiplier, H, W, D, pc_min, grid_size, radii_min=radii_min)

    def forward(self, pts, means3D, opas, semantics, scales, cov3D):
        single = pts.dim() == 2 or pts.shape[0] == 1
        pts, means3D, opas, semantics, scales, cov3D = self._inputs(pts, means3D, opas, semantics, scales, cov3D)
        self._check_points(pts)
        C = semantics.shape[-1]
        # GaussianFormer-2's semantics where no Gaussian counts, written by the splatting op's last kernel
        fallback = _fallback_row(C, means3D.dtype if means3D.dtype == torch.float64 else torch.float32,
                                 means3D.device)
        occ, sem, density = splat_cov_rows(
            means3D, cov3D, opas, semantics, self.grid, mode="probabilistic", support="cube",
            sigma=self.scale_multiplier, max_scales=scales, min_cube_radius=self.radii_min,
            fallback_semantics=fallback, query=pts, upper_triangle=True)
        out = (sem, occ, density)  # in the semantics' dtype, as the additive aggregator's
        return tuple(o.squeeze(0) for o in out) if single else out
