"""The Gaussian submanifold sparse convolution: the public functions and their checks, around the registered
ops of ``custom_ops.py`` (Warp kernels in ``kernels.py``), over a rulebook from ``rulebook.py``.

Public: :func:`submanifold_conv3d` and the module :class:`SubmanifoldConv3d` (and, from ``rulebook.py``,
:func:`gaussian_neighbours`, the reusable rulebook).

Three ways to form the products, same results: on CUDA (the default there) ``"gemm"`` runs tile GEMMs on
gathered 64-pair tiles of one offset (``gemm_kernels.py``, cuBLASDx: one launch per product; its module
compiles once per machine, about a minute, then loads from Warp's kernel cache); on the CPU (the default
there) ``"per_offset"`` gathers the pairs per offset and multiplies them with torch's (multi-threaded)
matmul, since Warp's CPU backend runs one thread; ``"implicit"``, a Warp kernel that multiplies each
Gaussian's neighbour rows by the weight without materialising pairs (``kernels.py``), is slower than the
GEMMs on a GPU and holds more memory (benchmarks/sparse_conv.py times each). Gathers and scatters are Warp kernels.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch

from .._checks import as_dtype, check_float, compute_dtype, empty_sum, result_dtype
from . import custom_ops as ops
from .plan import GEMM, ConvPlan, check_algorithm, plan_conv
from .rulebook import (
    GaussianNeighbours,
    call_neighbours,
    check_grid,
    check_kernel_size,
    check_rulebook,
    gaussian_neighbours,
    rulebook_tensors,
)


def submanifold_conv3d(features: torch.Tensor, neighbours: GaussianNeighbours, weight: torch.Tensor,
                       bias: Optional[torch.Tensor] = None, *, algorithm: Optional[str] = None,
                       plan: Optional[ConvPlan] = None) -> torch.Tensor:
    """Submanifold sparse 3D convolution over Gaussians.

    ``out[i] = sum over offsets o of (sum of the features of the Gaussians in voxel(i) + d_o) @ weight[o]``
    (+ bias), with ``d_o`` running over the k^3 cube around voxel(i). Gaussians sharing a voxel are summed
    into it and share its output (spconv leaves duplicate indices undefined; this is the rule here).
    Equals a dense ``conv3d`` (cross-correlation, padding (k - 1) / 2) of the voxelised features,
    read back at the occupied voxels. Dropped Gaussians (see :func:`gaussian_neighbours`) output 0.

    Args:
        features: ``[B, K, C_in]``.
        neighbours: from :func:`gaussian_neighbours` on the same ``B, K``.
        weight: ``[k^3, C_in, C_out]`` (offset o = (a_x * k + a_y) * k + a_z).
        bias: optional ``[C_out]``.
        algorithm: ``"gemm"`` (default on CUDA: tile GEMMs on gathered pair rows, one launch per product),
            ``"per_offset"`` (default on CPU: torch matmuls per kernel offset) or ``"implicit"`` (one Warp
            kernel over Gaussians and offsets), for testing and benchmarks.
        plan: a :class:`~stgs_kernels.sparse_conv.ConvPlan` to run the call with (then without ``algorithm``, which
            it holds); default: :func:`~stgs_kernels.sparse_conv.plan_conv`'s for the device and ``algorithm``.

    Returns ``[B, K, C_out]`` in the features' dtype (float32 or float64; for float16 / bfloat16 features the same
    half dtype, the products summed in float32 and rounded once), differentiable with respect to features, weight
    and bias, each gradient in its input's dtype. Half features are computed with in float32 by default; a plan
    with ``half_products`` reads them as stored and multiplies them on tensor cores (on CUDA) with the weight
    rounded to their dtype, as autocast rounds it.
    """
    if not isinstance(neighbours, GaussianNeighbours):
        raise TypeError(f"neighbours must come from gaussian_neighbours(), got {type(neighbours).__name__}")
    check_rulebook(neighbours)
    return _conv(features, neighbours, weight, bias, algorithm, plan)


def _conv(features: torch.Tensor, neighbours: GaussianNeighbours, weight: torch.Tensor, bias: Optional[torch.Tensor],
          algorithm: Optional[str], plan: Optional[ConvPlan] = None) -> torch.Tensor:
    """:func:`submanifold_conv3d` over a rulebook checked (or built in the call) before."""
    check_float("features", features)
    check_float("weight", weight)
    B, Kg = neighbours.batch, neighbours.num_gaussians
    if features.dim() != 3 or tuple(features.shape[:2]) != (B, Kg):
        raise ValueError(f"features must have shape [B, K, C_in] = [{B}, {Kg}, C_in] (the neighbours' sizes), "
                         f"got {tuple(features.shape)}")
    k3 = neighbours.kernel_size ** 3
    C_in = features.shape[-1]
    if weight.dim() != 3 or weight.shape[0] != k3 or weight.shape[1] != C_in:
        raise ValueError(f"weight must have shape [k^3, C_in, C_out] = [{k3}, {C_in}, C_out], "
                         f"got {tuple(weight.shape)}")
    C_out = weight.shape[2]
    if bias is not None and (not isinstance(bias, torch.Tensor) or tuple(bias.shape) != (C_out,)):
        raise ValueError(f"bias must have shape [{C_out}]")
    for name, t in (("features", features), ("weight", weight), ("bias", bias)):
        if t is not None and t.device != neighbours.device:
            raise ValueError(f"{name} is on {t.device} but the neighbours are on {neighbours.device}")
    check_algorithm(algorithm)
    if plan is None:
        plan = plan_conv(features.device.type, algorithm)
    elif not isinstance(plan, ConvPlan):
        raise TypeError(f"plan must be a ConvPlan (stgs_kernels.sparse_conv.plan_conv), got {type(plan).__name__}")
    elif algorithm is not None:
        raise ValueError("a call given a plan takes its algorithm from the plan: leave algorithm out")
    if plan.whole_rows and features.device.type != "cpu":
        raise ValueError("ConvPlan.whole_rows is for the CPU (its row kernels add without atomics within a range)")
    dt = compute_dtype(features, weight)
    nb = neighbours
    if B * Kg * C_in * C_out == 0:  # no Gaussian or no channel: every product is a sum over nothing
        out = empty_sum((B, Kg, C_out), dt, features, weight)
    else:
        # the host bounds only for the paths that slice pairs on the host (on CUDA, reading them synchronises)
        bounds = [] if plan.algorithm == GEMM else list(nb.offset_bounds)
        # half features the plan reads as stored (their products summed into float32); else in the compute dtype
        stored = dt == torch.float32 and ops.reads_half(features, plan)
        out = ops._subm_conv((features if stored else as_dtype(features, dt)).reshape(B * Kg, C_in),
                             as_dtype(weight, dt), rulebook_tensors(nb), bounds, plan.args()).reshape(B, Kg, C_out)
    if bias is not None:
        out = out + (nb.slot >= 0).reshape(B, Kg, 1).to(dt) * as_dtype(bias, dt)
    return as_dtype(out, result_dtype(features, dt))


class SubmanifoldConv3d(torch.nn.Module):
    """Submanifold convolution over Gaussians, a drop-in for GaussianFormer's ``spconv.SubMConv3d`` layer.

    ``weight`` has spconv 2.x's ``SubMConv3d`` layout ``[C_out, k, k, k, C_in]`` (kernel axes in the order
    of the index axes x, y, z), so GaussianFormer's self-encoding weights load unchanged. ``forward(features
    [B, K, C_in], means [B, K, 3])`` voxelises the means (``grid_size``, ``pc_range``) and returns
    ``[B, K, C_out]``; pass ``neighbours=`` to reuse a rulebook across layers. ``algorithm``: as
    :func:`submanifold_conv3d`'s (None: the device's default).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 5, grid_size=0.5,
                 pc_range: Sequence[float] = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0), bias: bool = False,
                 algorithm: Optional[str] = None):
        super().__init__()
        k = check_kernel_size(kernel_size)
        check_grid(grid_size, pc_range)
        check_algorithm(algorithm)
        self.algorithm = algorithm
        self.in_channels, self.out_channels, self.kernel_size = int(in_channels), int(out_channels), k
        self.grid_size, self.pc_range = grid_size, tuple(float(v) for v in pc_range)
        self.weight = torch.nn.Parameter(torch.empty(out_channels, k, k, k, in_channels))
        self.bias = torch.nn.Parameter(torch.zeros(out_channels)) if bias else None
        fan_in = in_channels * k ** 3
        torch.nn.init.uniform_(self.weight, -fan_in ** -0.5, fan_in ** -0.5)
        self._grid_checked = None  # see _grid

    def neighbours(self, means: torch.Tensor) -> GaussianNeighbours:
        return gaussian_neighbours(means, self.grid_size, self.pc_range, self.kernel_size)

    def _grid(self) -> tuple:
        """``check_grid`` of the layer's grid, worked out again only after ``grid_size`` or ``pc_range`` changed."""
        size = self.grid_size
        key = (tuple(size) if isinstance(size, (tuple, list)) else size, tuple(self.pc_range))
        kept = getattr(self, "_grid_checked", None)  # (a module pickled before it had one)
        if kept is None or kept[0] != key:
            kept = self._grid_checked = (key, check_grid(size, self.pc_range))
        return kept[1]

    def offset_weight(self) -> torch.Tensor:
        """The weight in the convolution's layout ``[k^3, C_in, C_out]``: a view of the parameter (the op makes it
        contiguous on each call, so every call reads the parameter as it is then, whatever wrote it)."""
        return self.weight.reshape(self.out_channels, self.kernel_size ** 3, self.in_channels).permute(1, 2, 0)

    def forward(self, features: torch.Tensor, means: torch.Tensor,
                neighbours: Optional[GaussianNeighbours] = None) -> torch.Tensor:
        if neighbours is not None:
            return submanifold_conv3d(features, neighbours, self.offset_weight(), self.bias, algorithm=self.algorithm)
        # a rulebook only this call sees: built on the checked grid, used unchecked (see call_neighbours)
        nb = call_neighbours(means, check_kernel_size(self.kernel_size), self._grid())
        return _conv(features, nb, self.offset_weight(), self.bias, self.algorithm)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"grid_size={self.grid_size}, pc_range={self.pc_range}, bias={self.bias is not None}"
                + (f", algorithm={self.algorithm!r}" if self.algorithm else ""))
