"""Warp kernels for the per-Gaussian inputs of the splatting passes: which Gaussians count, and the weights each
one adds into the voxels it touches.

* :func:`finite_rows_kernel`: ``valid[n]``, True where every value of row n of up to five ``[N, w]`` arrays is
  finite (a Gaussian with any non-finite parameter is dropped).
* :func:`gaussian_weights_kernel`: which Gaussians count (``valid``: flagged so by the caller, if it passes flags,
  and every value of its opacity, features, normaliser and up to three more arrays finite), the rows ``F`` the
  splatting kernels multiply by ``g``, and the geometry opacity of the log-transmittance, from opacities
  ``a [N]``, features ``c [N, C]`` and, in the probabilistic mode, ``norm [N] = |Sigma|^-1/2``:
  additive ``F = a c``; probabilistic ``F = (p c, p, 1)`` with ``p = a (2 pi)^-3/2 norm``; ``geo = a`` where the
  opacity enters the geometry term, else 1. The rows F of dropped Gaussians are 0, whatever their inputs.
* :func:`gaussian_weights_backward_kernel`: its gradient, exactly 0 for dropped Gaussians (never ``0 * NaN``).

One thread per Gaussian (the gradient: per Gaussian and block of channels); generic in the float type, the features
(and their gradient) also read and written as float16 / bfloat16 beside float32 sums.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..constants import GAUSS_NORM_3D
from .finish_kernels import channel_block


# whether every value of row n of ``a`` is finite (True for an array of no columns)
@wp.func
def row_finite(a: wp.array2d(dtype=Any), n: int):
    """1 where every value of row ``n`` of ``a`` is finite (an empty row counts as finite), else 0."""
    bad = int(0)
    for j in range(a.shape[1]):
        if not wp.isfinite(a[n, j]):
            bad = 1
    return bad == 0


@wp.kernel(enable_backward=False)
def finite_rows_kernel(
    a: wp.array2d(dtype=Any),
    b: wp.array2d(dtype=Any),
    c: wp.array2d(dtype=Any),
    d: wp.array2d(dtype=Any),
    e: wp.array2d(dtype=Any),
    valid: wp.array(dtype=wp.bool),
):
    """``valid[n]``: every value of row n of ``a`` .. ``e`` (each ``[N, w]``, ``w`` >= 0) is finite."""
    n = wp.tid()
    valid[n] = row_finite(a, n) and row_finite(b, n) and row_finite(c, n) and row_finite(d, n) and row_finite(e, n)


@wp.func
def opacity_and_density(opacities: wp.array(dtype=Any), norm: wp.array(dtype=Any), ok: bool, probabilistic: int,
                        n: int):
    """``(a, s)`` of Gaussian n: its opacity (0 if dropped) and the factor ``w = a s`` of its weight: 1 (additive) or
    ``(2 pi)^-3/2 norm`` (probabilistic; 0 if dropped)."""
    zero = opacities.dtype(0.0)
    a = wp.where(ok, opacities[n], zero)
    s = opacities.dtype(1.0)
    if probabilistic != 0:
        s = wp.where(ok, opacities.dtype(GAUSS_NORM_3D) * norm[n], zero)
    return a, s


@wp.kernel(enable_backward=False)
def gaussian_weights_kernel(
    opacities: wp.array(dtype=Any),
    features: wp.array2d(dtype=Any),
    norm: wp.array(dtype=Any),
    flags: wp.array(dtype=wp.bool),
    more_a: wp.array2d(dtype=Any),
    more_b: wp.array2d(dtype=Any),
    more_c: wp.array2d(dtype=Any),
    probabilistic: int,
    opacity_in_geometry: int,
    weights: wp.array2d(dtype=Any),
    geo: wp.array(dtype=Any),
    valid: wp.array(dtype=wp.bool),
):
    """``weights [N, P]``: C channels (additive) or C + 2 (probabilistic), then zeros up to P (the whole vector
    blocks the summing kernels read), ``geo [N]`` and ``valid [N]``; ``norm`` is read only by the probabilistic mode
    (it may be empty otherwise), ``flags [N]`` (False: dropped) only if not empty, ``more_*`` (``[N, w]``,
    ``w`` >= 0) only for their finiteness."""
    n = wp.tid()
    n_chan = features.shape[1]
    zero = opacities.dtype(0.0)
    one = opacities.dtype(1.0)
    bad = int(0)
    if flags.shape[0] > 0:
        if not flags[n]:
            bad = 1
    if not wp.isfinite(opacities[n]):
        bad = 1
    if probabilistic != 0:
        if not wp.isfinite(norm[n]):
            bad = 1
    ok = bad == 0 and row_finite(features, n) and row_finite(more_a, n) and row_finite(more_b, n)
    ok = ok and row_finite(more_c, n)
    valid[n] = ok
    a, s = opacity_and_density(opacities, norm, ok, probabilistic, n)
    w = a * s
    used = n_chan
    if probabilistic != 0:
        weights[n, n_chan] = w
        weights[n, n_chan + 1] = wp.where(ok, one, zero)
        used = n_chan + 2
    for c in range(n_chan):
        weights[n, c] = wp.where(ok, w * opacities.dtype(features[n, c]), zero)
    for c in range(used, weights.shape[1]):
        weights[n, c] = zero
    geo[n] = wp.where(opacity_in_geometry != 0, a, one)


@wp.kernel(enable_backward=False)
def gaussian_weights_backward_kernel(
    opacities: wp.array(dtype=Any),
    features: wp.array2d(dtype=Any),
    norm: wp.array(dtype=Any),
    valid: wp.array(dtype=wp.bool),
    probabilistic: int,
    opacity_in_geometry: int,
    per_thread: int,
    grad_weights: wp.array2d(dtype=Any),
    grad_geo: wp.array(dtype=Any),
    grad_opacities: wp.array(dtype=Any),
    grad_features: wp.array2d(dtype=Any),
    grad_norm: wp.array(dtype=Any),
):
    """Gradients of :func:`gaussian_weights_kernel` with respect to opacities, features and (probabilistic) norm,
    all written (0 for dropped Gaussians); ``grad_norm`` is written only by the probabilistic mode. Thread ``tid``
    -> (Gaussian, block of ``per_thread`` channels), the block fastest: with one channel per thread (the GPU)
    neighbouring threads read and write neighbouring elements of a Gaussian's rows, where a thread per Gaussian
    would have each store of a warp land in another row; with all C (the CPU) a thread does its whole Gaussian.
    The thread of each Gaussian's first block also sums ``d loss / d w`` over every channel and writes the
    opacity's (and norm's) gradient."""
    n_chan = features.shape[1]
    n, c0, c1 = channel_block(wp.tid(), n_chan, per_thread)
    zero = opacities.dtype(0.0)
    ok = valid[n]
    a, s = opacity_and_density(opacities, norm, ok, probabilistic, n)  # w = a s, so d w / d a = s
    w = a * s
    for c in range(c0, c1):
        grad_features[n, c] = grad_features.dtype(wp.where(ok, w * grad_weights[n, c], zero))
    if c0 == 0:
        # d loss / d w = sum_c gF_c c_c (+ gF_C, the probability channel)
        gw = zero
        for c in range(n_chan):
            gw += wp.where(ok, grad_weights[n, c] * opacities.dtype(features[n, c]), zero)
        if probabilistic != 0:
            gw += wp.where(ok, grad_weights[n, n_chan], zero)
            grad_norm[n] = wp.where(ok, gw * a * opacities.dtype(GAUSS_NORM_3D), zero)
        ga = gw * s
        if opacity_in_geometry != 0:
            ga += wp.where(ok, grad_geo[n], zero)
        grad_opacities[n] = wp.where(ok, ga, zero)


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        register(finite_rows_kernel, scalar, {"a": a2, "b": a2, "c": a2, "d": a2, "e": a2})
        register(gaussian_weights_kernel, scalar,
                 {"opacities": a1, "features": a2, "norm": a1, "more_a": a2, "more_b": a2, "more_c": a2,
                  "weights": a2, "geo": a1}, half_storage="features")
        register(gaussian_weights_backward_kernel, scalar,
                 {"opacities": a1, "features": a2, "norm": a1, "per_thread": int, "grad_weights": a2, "grad_geo": a1,
                  "grad_opacities": a1, "grad_features": a2, "grad_norm": a1},
                 half_storage=("features", "grad_features"))


_register_overloads()
