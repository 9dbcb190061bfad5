"""Gaussian-to-voxel splatting: the public functions, their input checks and the torch glue around the
registered ops of ``custom_ops.py`` (autograd, ``torch.compile``, current CUDA stream).

Two public entries:

* :func:`splat_gaussians` takes Gaussians as (mean, scale, rotation) and builds the inverse covariance
  itself (a Warp kernel, differentiable through the quaternion normalisation);
* :func:`splat_gaussians_cov` takes a precomputed inverse covariance.

Both end in the same core: a support pass (box and chunk count per Gaussian), a scatter pass and, for
gradients, gather passes (see the ``*_kernels.py`` modules beside this one).
"""

from __future__ import annotations

import math
import os
from typing import Optional

import torch

from .._checks import as_dtype, bounded_cache, check_float, compute_dtype, result_dtype
from ..constants import MIN_SCALE, PROB_EPS
from ..grid import GridSpec
from . import custom_ops as ops
from .plan import SplatPlan, check_algorithm, check_chunk_size, plan_splat

MODES = ("additive", "probabilistic")
SUPPORTS = ("ellipsoid", "cube")
# ----------------------------------------------------------------------------------------------------
# input checks


def _check_tensor(name: str, t, rank: int, last: Optional[int] = None) -> None:
    check_float(name, t)
    if t.dim() != rank or (last is not None and t.shape[-1] != last):
        want = "[" + ", ".join(["B", "K", "C"][: rank - (last is not None)] + ([str(last)] if last else [])) + "]"
        raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)}")


def _check_common(
    means, opacities, features, grid, mode, support, sigma, others: dict
) -> tuple[int, int, int, torch.dtype]:
    _check_tensor("means", means, 3, 3)
    if isinstance(opacities, torch.Tensor) and opacities.dim() == 3 and opacities.shape[-1] == 1:
        opacities = opacities[..., 0]
    _check_tensor("opacities", opacities, 2)
    _check_tensor("features", features, 3)
    B, K_, _ = means.shape
    C = features.shape[-1]
    if C < 1:
        raise ValueError(f"features must have at least one channel, got shape {tuple(features.shape)}")
    if B < 1:
        raise ValueError(f"means must have a batch dimension B >= 1, got shape {tuple(means.shape)}")
    device = means.device
    tensors = {"opacities": opacities, "features": features, **others}
    for name, t in tensors.items():
        if t.shape[:2] != (B, K_):
            raise ValueError(f"{name} has leading dimensions {tuple(t.shape[:2])}, "
                             f"expected (B, K) = {(B, K_)} of means")
        if t.device != device:
            raise ValueError(f"{name} is on {t.device} but means is on {device}")
    if not isinstance(grid, GridSpec):
        raise TypeError(f"grid must be a GridSpec, got {type(grid).__name__}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if support not in SUPPORTS:
        raise ValueError(f"support must be one of {SUPPORTS}, got {support!r}")
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive finite number, got {sigma!r}")
    dtype = compute_dtype(means, opacities, features, *others.values())
    _check_output_fits(B, C, grid, mode, dtype, device)
    return B, K_, C, dtype


_DEVICE_BYTES: dict = {}


def _device_bytes(device: torch.device) -> int:
    """The memory of ``device`` (0: unknown): a CUDA device's total, the CPU's physical memory (read once)."""
    def read() -> int:
        if device.type == "cuda":
            return int(torch.cuda.get_device_properties(device).total_memory)
        if device.type == "cpu" and hasattr(os, "sysconf"):
            try:
                return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
            except (ValueError, OSError):
                return 0
        return 0
    return bounded_cache(_DEVICE_BYTES, str(device), read)


def _check_output_fits(B: int, C: int, grid: GridSpec, mode: str, dtype: torch.dtype, device: torch.device) -> None:
    """``ValueError`` with the size it would need where the outputs alone could not fit the device's memory
    (additive ``[B, C, X, Y, Z]``; probabilistic the semantics, the sums and two ``[B, X, Y, Z]``), before anything
    is allocated: an allocation that large would otherwise run the machine out of memory."""
    if torch.compiler.is_compiling():  # (an eager call of the same shapes has been checked)
        return
    per_voxel = C if mode == "additive" else 2 * C + 4
    need = B * grid.num_voxels * per_voxel * dtype.itemsize
    have = _device_bytes(device)
    if have and need > have:
        raise ValueError(f"the output grid needs {need / 2 ** 30:.1f} GiB ({B} x {grid.num_voxels:,} voxels x "
                         f"{per_voxel} values of {dtype}) but the {device.type} device has {have / 2 ** 30:.1f} GiB: "
                         f"use a coarser grid, a smaller batch or fewer channels")


def _check_mode_options(mode: str, opacity_in_geometry: bool, extras: bool = False) -> None:
    """Options that do something in the probabilistic mode only are refused in the additive mode."""
    if mode == "additive" and (opacity_in_geometry or extras):
        name = "opacity_in_geometry" if opacity_in_geometry else "extras"
        raise ValueError(f"{name} is for mode='probabilistic' only (the additive mode has no geometry term and no "
                         f"extra outputs)")


def _check_fallback(fallback, mode: str, C: int, device: torch.device, dtype: torch.dtype) -> Optional[torch.Tensor]:
    """``fallback_semantics`` checked (``[C]``, on ``device``; its values are taken as given, unread on the host so
    that a call never waits for the GPU) and in ``dtype``, or None."""
    if fallback is None:
        return None
    if mode != "probabilistic":
        raise ValueError("fallback_semantics is for mode='probabilistic' only")
    check_float("fallback_semantics", fallback)
    if tuple(fallback.shape) != (C,):
        raise ValueError(f"fallback_semantics must have shape [C] = [{C}], got {tuple(fallback.shape)}")
    if fallback.device != device:
        raise ValueError(f"fallback_semantics is on {fallback.device} but means is on {device}")
    return fallback.detach().to(dtype).contiguous()


def _check_min_cube_radius(r) -> None:
    if isinstance(r, bool) or not isinstance(r, int) or r < 0:
        raise ValueError(f"min_cube_radius must be an integer >= 0, got {r!r}")


def _per_gaussian(opacities: torch.Tensor, B: int, K: int) -> torch.Tensor:
    """``[B, K]`` opacities from ``[B, K]`` (itself: no view, which would cost an autograd node) or ``[B, K, 1]``."""
    return opacities if opacities.dim() == 2 else opacities.reshape(B, K)


def _finite_rows(*tensors: torch.Tensor) -> torch.Tensor:
    """``[B, K]`` bool: True where every value of Gaussian (b, k) in every tensor ``[B, K, ...]`` (up to five, of one
    dtype) is finite; one kernel (``stgs::finite_rows``)."""
    B, K_ = tensors[0].shape[:2]
    return ops._finite_rows([t.detach().reshape(B * K_, math.prod(t.shape[2:])) for t in tensors]).reshape(B, K_)


def _where_valid(t: torch.Tensor, valid: torch.Tensor, fill: float) -> torch.Tensor:
    """Replace rows of dropped Gaussians by ``fill`` so that their (zero) gradients stay finite.

    ``fill`` is a Python number on purpose: a tensor fill would be copied from the host, which makes
    torch wait for the GPU on every call."""
    mask = valid.reshape(valid.shape + (1,) * (t.dim() - valid.dim()))
    return torch.where(mask, t, fill)


# positions of (xx, xy, xz, yy, yz, zz) in a flattened 3 x 3 matrix: its upper triangle, and the same entries
# mirrored into the lower one
UPPER_ENTRIES = ops.UPPER_ENTRIES
LOWER_ENTRIES = (0, 3, 6, 4, 7, 8)
_ENTRY_INDEX: dict = {}


def matrix_entries(m: torch.Tensor, entries: tuple) -> torch.Tensor:
    """``[..., 3, 3]`` -> ``[..., len(entries)]``, the flattened matrix's ``entries``: one ``index_select`` with
    an index made once per device (its gradient is one index-add, where a stack of single entries takes a
    zero-filled copy per entry and their sum)."""
    idx = bounded_cache(_ENTRY_INDEX, (m.device, entries), lambda: torch.tensor(entries, device=m.device))
    return m.flatten(-2).index_select(-1, idx)


def inverse_covariance_6(inv_cov_3x3: torch.Tensor) -> torch.Tensor:
    """``[..., 3, 3]`` -> the 6 unique entries ``(xx, xy, xz, yy, yz, zz)`` of its symmetric part."""
    return 0.5 * (matrix_entries(inv_cov_3x3, UPPER_ENTRIES) + matrix_entries(inv_cov_3x3, LOWER_ENTRIES))


def _plan_of(plan: Optional[SplatPlan], B: int, K: int, C: int, grid: GridSpec, mode: str, device: torch.device,
             chunk_size: Optional[int], algorithm: str) -> SplatPlan:
    """The call's plan: ``plan`` as given (then ``chunk_size`` and ``algorithm`` must be left at their defaults: the
    plan holds both), or :func:`~.plan.plan_splat`'s for the call's sizes, device and options."""
    check_chunk_size(chunk_size)
    check_algorithm(algorithm)
    if plan is None:
        return plan_splat(B, K, C, grid, mode == "probabilistic", device.type, chunk_size, algorithm)
    if not isinstance(plan, SplatPlan):
        raise TypeError(f"plan must be a SplatPlan (stgs_kernels.splat.plan_splat), got {type(plan).__name__}")
    if chunk_size is not None or algorithm != "auto":
        raise ValueError("a call given a plan takes its chunk_size and algorithm from the plan: leave them out")
    return plan


def _splat_core(means, inv_cov, opacities, features, flags, checked, *, cube_radius, grid, mode, support, sigma,
                opacity_in_geometry, min_cube_radius, fallback, plan: SplatPlan, sqrt_det=None, query=None):
    """The splat shared by both public functions (one op, ``stgs::splat_grid``), on checked inputs of the compute
    dtype: ``means [B, K, 3]``, ``inv_cov [B, K, 6]``, ``opacities [B, K]``, ``features [B, K, C]`` (with ``query``
    also float16 / bfloat16), ``cube_radius [B, K]`` or ``[B, K, 3]`` (the scales, the largest of which counts:
    cube support) or None; the other settings as the public functions take them, ``plan`` the call's
    (:func:`_plan_of`). A Gaussian is dropped where ``flags [B, K]`` (bool, or None) is False or any value of its
    opacity, features or of the tensors ``checked`` (up to 3, ``[B, K, ...]``) is not finite (the weights kernel
    decides; a dropped Gaussian's inputs may hold anything).
    ``sqrt_det`` ``[B, K]``: ``|Sigma|^-1/2`` of each Gaussian where the caller knows it exactly (from the scales);
    otherwise it is computed from ``inv_cov``. ``fallback``: the checked ``fallback_semantics`` (``[C]``, the
    compute dtype) or None.

    Returns the outputs as rows of the grid's voxels in its order (V = X Y Z, x-major, z fastest): additive the
    sums ``[B, V, C]``; probabilistic ``(occupancy [B, V], semantics [B, V, C], sums [B, V, C + 2])``, the sums'
    channels ``(sum p c, sum p, sum g)`` (:func:`grid_layout` makes the public layout).

    With ``query`` (``[B, N, 3]`` points of the compute dtype; the caller leaves out ``flags``, ``sqrt_det`` and
    ``opacity_in_geometry``, which :func:`splat_cov_rows` checks) the results are read at the voxels holding the
    points, zeros outside the grid, in the same op: additive ``[B, N, C]``; probabilistic ``(occupancy [B, N],
    semantics [B, N, C], density [B, N])``."""
    B, K_, C = features.shape
    N = B * K_
    dt = means.dtype  # the compute dtype (features may be half with a query)
    none = means.new_empty(0)  # each input the op does not use (never written: one tensor serves them all)
    # the support kernel reads the cube radius only for cube support
    radius = none.view(0, 1) if cube_radius is None else as_dtype(cube_radius.reshape(N, -1).detach(), dt).contiguous()
    flags = means.new_empty(0, dtype=torch.bool) if flags is None else flags
    more = [t.detach().reshape(N, math.prod(t.shape[2:])) for t in checked]
    # probabilistic: F = (p c, p, 1) with p = a (2 pi)^-3/2 |A|^1/2; additive: F = a c
    prob = mode == "probabilistic"
    if query is not None:
        out, occupancy, density, *_ = ops._splat_grid_query(
            means, inv_cov, opacities, features, radius, more, none if fallback is None else fallback, query, prob,
            SUPPORTS.index(support), float(sigma), int(min_cube_radius), list(grid.origin), grid.voxel_size,
            list(grid.shape), plan.args(), PROB_EPS)
        return (occupancy, out, density) if prob else out
    if prob and sqrt_det is None:
        # one kernel each way, in float64 inside (see covariance_kernels.sqrt_det_kernel)
        sqrt_det = ops._sqrt_det(inv_cov.reshape(N, 6).contiguous())
    norm = sqrt_det if prob else none
    fallback = none if fallback is None else fallback
    out, occupancy, sums, *_ = ops._splat_grid(
        means, inv_cov, opacities, features, norm, radius, flags, more, fallback, prob,
        bool(prob and opacity_in_geometry), SUPPORTS.index(support), float(sigma), int(min_cube_radius),
        list(grid.origin), grid.voxel_size, list(grid.shape), plan.args(), PROB_EPS)
    return (occupancy, out, sums) if prob else out


def grid_layout(rows, grid: GridSpec, extras: bool = False, dtype: Optional[torch.dtype] = None):
    """:func:`_splat_core`'s rows in the public functions' layout: ``[B, C, X, Y, Z]`` (channels-last views) and
    ``[B, X, Y, Z]``; probabilistic ``(occupancy, semantics)``, with ``extras`` also ``density = sum g`` and
    ``probability = sum p``; each output in ``dtype`` (default: the rows')."""
    X, Y, Z = grid.shape
    if isinstance(rows, torch.Tensor):
        B, _, C = rows.shape
        return as_dtype(rows, dtype or rows.dtype).reshape(B, X, Y, Z, C).permute(0, 4, 1, 2, 3)
    occupancy, semantics, sums = (as_dtype(t, dtype or t.dtype) for t in rows)
    B, _, C = semantics.shape
    occupancy = occupancy.reshape(B, X, Y, Z)
    semantics = semantics.reshape(B, X, Y, Z, C).permute(0, 4, 1, 2, 3)
    if extras:
        return occupancy, semantics, sums[..., C + 1].reshape(B, X, Y, Z), sums[..., C].reshape(B, X, Y, Z)
    return occupancy, semantics


_COMMON_DOC = """
    Args (shared):
        opacities: ``[B, K]`` (or ``[B, K, 1]``) opacity a of each Gaussian.
        features: ``[B, K, C]`` per-Gaussian features c (any C >= 1, e.g. semantic logits).
        grid: the :class:`~stgs_kernels.GridSpec` rendered into.
        mode: ``"additive"`` (paper eq. 1, GaussianFormer): ``O_c(x) = sum_i a_i g_i(x) c_ic``, returned as
            ``[B, C, X, Y, Z]``. ``"probabilistic"`` (GaussianFormer-2): returns ``(occupancy [B, X, Y, Z],
            semantics [B, C, X, Y, Z])`` with ``occupancy = 1 - prod_i (1 - o_i g_i)`` and ``semantics =
            sum_i p_i c_i / sum_i p_i``, ``p_i = a_i g_i (2 pi)^-3/2 |Sigma_i|^-1/2``. ``o_i = 1`` by default
            (as GaussianFormer-2's code, which leaves a_i out of the geometry term); ``o_i = a_i`` with
            ``opacity_in_geometry=True``. Voxels with ``sum_i p_i <= 1e-9`` get ``fallback_semantics``.
            Each factor ``1 - o_i g_i`` is clamped to at least 1e-6 so the log-space product stays finite.
        support: ``"ellipsoid"``: a Gaussian touches the voxels whose centres lie in the axis-aligned box of
            its ``sigma``-sigma ellipsoid (half-extent ``sigma * sqrt(Sigma_jj)`` along axis j).
            ``"cube"``: GaussianFormer's cube, the voxel holding the mean (``floor((m - origin) / voxel)``)
            +- ``ceil(max(sigma * max(s), min_cube_radius * voxel) / voxel)`` voxels per axis
            (``min_cube_radius`` defaults to 1, GaussianFormer-2's ``radii_min``).
        sigma: support size in standard deviations (GaussianFormer's ``scale_multiplier``), default 3.
        opacity_in_geometry: see ``mode``; probabilistic only.
        fallback_semantics: probabilistic only: ``[C]`` semantics of the voxels where ``sum_i p_i <= 1e-9`` (no
            gradient flows to it); default uniform ``1/C``. GaussianFormer-2 uses ``1/(C-1)`` for every class but
            the last (empty) and 0 for that one (``compat.gaussianformer.ProbLocalAggregator`` passes it).
        extras: probabilistic only: also return ``density = sum_i g_i`` and ``probability = sum_i p_i``, both
            ``[B, X, Y, Z]`` (GaussianFormer-2's ``density`` and normaliser).
        chunk_size: voxels per work item of the scattering passes, an integer in ``[1, 2**20]`` (tuning only;
            default 256 on the CPU, 64 on CUDA).
        algorithm: how the forward pass sums: ``"scatter"``: each Gaussian adds into the voxels of its box with
            atomics; ``"gather"``: Gaussians are binned into tiles of 4 x 4 x 4 voxels and each voxel sums, in
            registers, the Gaussians of its tile whose box holds it (a Gaussian whose box meets more tiles than
            the tile lists allow is scattered on top: 125 on the CPU; on CUDA as many as 2^24 list entries
            allow for the B K Gaussians, between 27 and 1024). The same sums up to float summation order; the
            backward pass is the same for both. ``"auto"`` (default): ``"gather"`` on CUDA and on a CPU with
            several threads (``torch.get_num_threads()``: the voxels sum on every core at once), ``"scatter"`` on
            one CPU thread.
        plan: a :class:`~stgs_kernels.splat.SplatPlan` to run the call with (then without ``chunk_size`` and
            ``algorithm``, which it holds); default: :func:`~stgs_kernels.splat.plan_splat`'s for the call's sizes,
            device and options, decided once per distinct key.

    Outputs are in the features' dtype: float32 or float64 (float64 if any input is float64); for float16 /
    bfloat16 features the same half dtype, every sum run in float32 and rounded once (the geometry, opacities and
    features are used in float32 then: means and covariances are ill-conditioned in half). The ``[B, C, X, Y, Z]``
    tensors are channels-last views (memory ``[B, X, Y, Z, C]``); call ``.contiguous()`` if you need the other
    layout. Gradients come back in each input's dtype. Outputs are differentiable with respect to means, the
    covariance parameters, opacities and features (first order).

    Bad values: a Gaussian with any non-finite parameter, or (cov entry) an inverse covariance that is not
    positive definite, is dropped: it contributes nothing and gets zero gradient. Gaussians partly or
    wholly outside the grid contribute exactly the part inside. Work and memory do not grow with the
    Gaussians' box volumes beyond the output grid.
"""


def splat_gaussians(  # noqa: D417 (the shared arguments' descriptions are appended from _COMMON_DOC)
    means: torch.Tensor,
    scales: torch.Tensor,
    rotations: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    grid: GridSpec,
    mode: str = "additive",
    support: str = "ellipsoid",
    sigma: float = 3.0,
    *,
    opacity_in_geometry: bool = False,
    extras: bool = False,
    fallback_semantics: Optional[torch.Tensor] = None,
    min_scale: float = MIN_SCALE,
    min_cube_radius: int = 1,
    chunk_size: Optional[int] = None,
    algorithm: str = "auto",
    plan: Optional[SplatPlan] = None,
):
    """Render 3D Gaussians into a dense voxel grid.

    ``g_i(x) = exp(-1/2 (x - m_i)^T Sigma_i^-1 (x - m_i))`` at every voxel centre x, with
    ``Sigma_i = R_i diag(s_i)^2 R_i^T`` and ``R_i`` from the normalised quaternion ``r_i``.

    Args:
        means: ``[B, K, 3]`` centres m in metres (grid frame).
        scales: ``[B, K, 3]`` standard deviations s along the Gaussian's axes, metres. Values below
            ``min_scale`` (default 1e-4 m, negative ones included) are clamped to it, values above 1e6 m
            (``constants.MAX_SCALE``) to that, with zero gradient there.
        rotations: ``[B, K, 4]`` quaternions ``(w, x, y, z)``, normalised inside (gradients flow through the
            normalisation); a quaternion of norm below 1e-12 counts as the identity.
    """
    _check_tensor("scales", scales, 3, 3)
    _check_tensor("rotations", rotations, 3, 4)
    B, K_, C, dt = _check_common(means, opacities, features, grid, mode, support, sigma,
                                 {"scales": scales, "rotations": rotations})
    _check_min_cube_radius(min_cube_radius)
    _check_mode_options(mode, opacity_in_geometry, extras)
    plan = _plan_of(plan, B, K_, C, grid, mode, means.device, chunk_size, algorithm)
    fallback = _check_fallback(fallback_semantics, mode, C, means.device, dt)
    if not (math.isfinite(min_scale) and min_scale > 0):
        raise ValueError(f"min_scale must be a positive finite number, got {min_scale!r}")
    out_dtype = result_dtype(features, dt)
    means, scales, rotations, features = (as_dtype(t, dt) for t in (means, scales, rotations, features))
    opacities = as_dtype(_per_gaussian(opacities, B, K_), dt)
    prob = mode == "probabilistic"
    # one op each way for the whole call: the finiteness check, the inverse covariance and the splat
    out, occupancy, sums, *_ = ops._splat_gaussians_grid(
        means, scales, rotations, opacities, features, means.new_empty(0) if fallback is None else fallback,
        float(min_scale), prob, bool(prob and opacity_in_geometry), SUPPORTS.index(support), float(sigma),
        int(min_cube_radius), list(grid.origin), grid.voxel_size, list(grid.shape), plan.args(), PROB_EPS)
    rows = (occupancy, out, sums) if prob else out
    return grid_layout(rows, grid, extras, out_dtype)


splat_gaussians.__doc__ += _COMMON_DOC


def splat_gaussians_cov(  # noqa: D417 (the shared arguments' descriptions are appended from _COMMON_DOC)
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    grid: GridSpec,
    mode: str = "additive",
    support: str = "ellipsoid",
    sigma: float = 3.0,
    *,
    max_scales: Optional[torch.Tensor] = None,
    opacity_in_geometry: bool = False,
    extras: bool = False,
    fallback_semantics: Optional[torch.Tensor] = None,
    min_cube_radius: int = 1,
    chunk_size: Optional[int] = None,
    algorithm: str = "auto",
    plan: Optional[SplatPlan] = None,
):
    """:func:`splat_gaussians` for pipelines that already have the inverse covariance.

    Args:
        means: ``[B, K, 3]``.
        inv_cov: ``[B, K, 3, 3]`` inverse covariance (its symmetric part is used), or ``[B, K, 6]`` holding
            its unique entries in the order ``(xx, xy, xz, yy, yz, zz)``. Gradients come back in the same
            layout.
        max_scales: ``[B, K]`` largest standard deviation of each Gaussian, used by ``support="cube"``, or
            ``[B, K, 3]`` its three standard deviations (the largest counts: the kernel takes it, no torch op);
            when omitted it is computed from the smallest eigenvalue of ``inv_cov``. A Gaussian with an entry
            that is not finite is dropped.
    """
    _check_mode_options(mode, opacity_in_geometry, extras)
    rows = splat_cov_rows(means, inv_cov, opacities, features, grid, mode, support, sigma, max_scales=max_scales,
                          opacity_in_geometry=opacity_in_geometry, fallback_semantics=fallback_semantics,
                          min_cube_radius=min_cube_radius, chunk_size=chunk_size, algorithm=algorithm, plan=plan)
    computed = rows.dtype if isinstance(rows, torch.Tensor) else rows[0].dtype
    return grid_layout(rows, grid, extras, result_dtype(features, computed))


splat_gaussians_cov.__doc__ += _COMMON_DOC


def splat_cov_rows(
    means: torch.Tensor,
    inv_cov: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    grid: GridSpec,
    mode: str = "additive",
    support: str = "ellipsoid",
    sigma: float = 3.0,
    *,
    max_scales: Optional[torch.Tensor] = None,
    opacity_in_geometry: bool = False,
    fallback_semantics: Optional[torch.Tensor] = None,
    min_cube_radius: int = 1,
    chunk_size: Optional[int] = None,
    algorithm: str = "auto",
    plan: Optional[SplatPlan] = None,
    query: Optional[torch.Tensor] = None,
    upper_triangle: bool = False,
):
    """:func:`splat_gaussians_cov` (the same arguments but ``extras``) with its outputs as rows of the grid's voxels in
    its order, x-major, z fastest (V = X Y Z): additive ``[B, V, C]``; probabilistic ``(occupancy [B, V], semantics
    [B, V, C], sums [B, V, C + 2])``, the sums' channels ``(sum p c, sum p, sum g)``: what a caller that reads the
    voxels in that order (the ``compat`` aggregators) takes without the public layout's views.

    With ``query``, points ``[B, N, 3]`` (no gradient flows to them; ``max_scales`` must be given for the cube
    support, and ``opacity_in_geometry`` left False), the results are read at the voxels holding the points, zeros
    at a point outside the grid, in the same op each way: additive ``[B, N, C]``; probabilistic ``(occupancy [B,
    N], semantics [B, N, C], density [B, N])``, density ``sum g``, in the features' dtype where they are float16 /
    bfloat16 (float32 sums rounded once; without ``query`` the rows stay in the compute dtype, which the caller
    rounds as it lays them out). With ``query`` and ``upper_triangle``, the
    ``[B, K, 3, 3]`` matrices' upper triangle is read as they are (GaussianFormer's convention), inside the op, and
    their gradient lands there, zeros below."""
    if not isinstance(inv_cov, torch.Tensor):
        raise TypeError(f"inv_cov must be a torch.Tensor, got {type(inv_cov).__name__}")
    if upper_triangle:
        if query is None or inv_cov.dim() != 4 or tuple(inv_cov.shape[-2:]) != (3, 3):
            raise ValueError(f"upper_triangle reads [B, K, 3, 3] matrices and needs a query, got inv_cov of shape "
                             f"{tuple(inv_cov.shape)}" + ("" if query is not None else " and no query"))
        check_float("inv_cov", inv_cov)
        inv6 = inv_cov  # the op takes the upper triangle, and checks it for finiteness
    elif inv_cov.dim() == 4:
        if tuple(inv_cov.shape[-2:]) != (3, 3):
            raise ValueError(f"inv_cov must have shape [B, K, 3, 3] or [B, K, 6], got {tuple(inv_cov.shape)}")
        _check_tensor("inv_cov", inv_cov.flatten(2), 3, 9)
        inv6 = inverse_covariance_6(inv_cov)
    else:
        _check_tensor("inv_cov", inv_cov, 3, 6)
        inv6 = inv_cov
    others = {"inv_cov": inv6}
    if max_scales is not None:
        check_float("max_scales", max_scales)
        if max_scales.dim() != 2 and (max_scales.dim() != 3 or max_scales.shape[-1] != 3):
            raise ValueError(f"max_scales must have shape [B, K] or [B, K, 3], got {tuple(max_scales.shape)}")
        others["max_scales"] = max_scales
    B, K_, C, dt = _check_common(means, opacities, features, grid, mode, support, sigma, others)
    _check_min_cube_radius(min_cube_radius)
    _check_mode_options(mode, opacity_in_geometry)
    plan = _plan_of(plan, B, K_, C, grid, mode, means.device, chunk_size, algorithm)
    fallback = _check_fallback(fallback_semantics, mode, C, means.device, dt)
    # read at query points, half features go to the op as they are (read as stored, results in their dtype)
    keep = query is not None and result_dtype(features, dt) != dt
    means, inv6, features = as_dtype(means, dt), as_dtype(inv6, dt), features if keep else as_dtype(features, dt)
    opacities = as_dtype(_per_gaussian(opacities, B, K_), dt)
    checked = [means] if upper_triangle else [means, inv6]
    if max_scales is not None:
        checked.append(as_dtype(max_scales, dt))
    # nothing needs filling for the kernels: the weights kernel drops a Gaussian with any non-finite value of these,
    # its opacity or features (reading them as 0 there), the support kernel gives it an empty box, so no kernel
    # reads its other values, and their gradients are the kernels' zeros (the normaliser's backward writes zeros
    # where the determinant is not finite); only the eigenvalues below need finite matrices
    flags = None
    if support == "cube" and max_scales is None:
        flags = _finite_rows(means, inv6, opacities, features)
        inv6 = _where_valid(inv6, flags, 0.0)
    if support == "cube":
        if max_scales is None:
            a = inv6.detach()
            full = torch.stack([a[..., [0, 1, 2]], a[..., [1, 3, 4]], a[..., [2, 4, 5]]], dim=-2)
            lam_min = torch.linalg.eigvalsh(full)[..., 0]
            max_scales = lam_min.clamp_min(torch.finfo(dt).tiny).rsqrt()
        cube_radius = max_scales.detach()
    else:
        cube_radius = None
    if query is not None:
        check_float("query", query)
        if (support == "cube" and flags is not None) or opacity_in_geometry:
            raise ValueError("a splat read at query points takes the cube support's max_scales and no "
                             "opacity_in_geometry")
        if query.dim() != 3 or query.shape[0] != B or query.shape[-1] != 3 or query.device != means.device:
            raise ValueError(f"query must have shape [B, N, 3] with B = {B}, on the means' device, got "
                             f"{tuple(query.shape)} on {query.device}")
        query = as_dtype(query.detach(), dt).contiguous()
    return _splat_core(means, inv6, opacities, features, flags, checked, cube_radius=cube_radius, grid=grid,
                       mode=mode, support=support, sigma=sigma, opacity_in_geometry=opacity_in_geometry,
                       min_cube_radius=min_cube_radius, fallback=fallback, plan=plan, query=query)
