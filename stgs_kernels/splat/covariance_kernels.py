"""Warp kernels for the inverse covariances of Gaussians: ``A = R diag(1/s^2) R^T`` from scales and
quaternions, and the probabilistic mode's normaliser ``|A|^(1/2)`` with its gradient.

``A`` is stored as its 6 unique entries ``(xx, xy, xz, yy, yz, zz)``. Every kernel is generic in the float
type (float32 in production, float64 for gradient checks).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..constants import MAX_SCALE, QUAT_EPS


@wp.kernel
def inverse_covariance_kernel(
    scales: wp.array2d(dtype=Any),
    rotations: wp.array2d(dtype=Any),
    min_scale: Any,
    inv_cov: wp.array2d(dtype=Any),
):
    """A = R diag(1/s^2) R^T with R from the normalised quaternion (w, x, y, z); s clamped to
    [min_scale, MAX_SCALE]."""
    i = wp.tid()
    one = type(min_scale)(1.0)
    two = type(min_scale)(2.0)
    top = type(min_scale)(MAX_SCALE)
    sx = wp.min(wp.max(scales[i, 0], min_scale), top)
    sy = wp.min(wp.max(scales[i, 1], min_scale), top)
    sz = wp.min(wp.max(scales[i, 2], min_scale), top)
    # a quaternion whose squares would overflow (float32's do from a norm of about 2e19) or underflow is
    # divided by its largest component first; the normalised result is the same, and others are taken as they
    # are (the same rounding as a plain normalisation)
    big = wp.max(wp.max(wp.abs(rotations[i, 0]), wp.abs(rotations[i, 1])),
                 wp.max(wp.abs(rotations[i, 2]), wp.abs(rotations[i, 3])))
    rescale = big > type(min_scale)(1.0e15) or (big < type(min_scale)(1.0e-15) and big > type(min_scale)(0.0))
    unit = wp.where(rescale, big, one)
    qw = rotations[i, 0] / unit
    qx = rotations[i, 1] / unit
    qy = rotations[i, 2] / unit
    qz = rotations[i, 3] / unit
    # sqrt only of a safe value: its adjoint at 0 would be infinite (0 * inf = NaN for a zero quaternion)
    norm2 = qw * qw + qx * qx + qy * qy + qz * qz
    root = wp.sqrt(wp.where(norm2 > type(min_scale)(0.0), norm2, one))
    valid = norm2 > type(min_scale)(0.0) and unit * root > type(min_scale)(QUAT_EPS)  # the norm, past eps
    safe = wp.where(valid, root, one)
    w = wp.where(valid, qw / safe, one)
    x = wp.where(valid, qx / safe, type(min_scale)(0.0))
    y = wp.where(valid, qy / safe, type(min_scale)(0.0))
    z = wp.where(valid, qz / safe, type(min_scale)(0.0))
    r00 = one - two * (y * y + z * z)
    r01 = two * (x * y - w * z)
    r02 = two * (x * z + w * y)
    r10 = two * (x * y + w * z)
    r11 = one - two * (x * x + z * z)
    r12 = two * (y * z - w * x)
    r20 = two * (x * z - w * y)
    r21 = two * (y * z + w * x)
    r22 = one - two * (x * x + y * y)
    ix = one / (sx * sx)
    iy = one / (sy * sy)
    iz = one / (sz * sz)
    inv_cov[i, 0] = r00 * r00 * ix + r01 * r01 * iy + r02 * r02 * iz
    inv_cov[i, 1] = r00 * r10 * ix + r01 * r11 * iy + r02 * r12 * iz
    inv_cov[i, 2] = r00 * r20 * ix + r01 * r21 * iy + r02 * r22 * iz
    inv_cov[i, 3] = r10 * r10 * ix + r11 * r11 * iy + r12 * r12 * iz
    inv_cov[i, 4] = r10 * r20 * ix + r11 * r21 * iy + r12 * r22 * iz
    inv_cov[i, 5] = r20 * r20 * ix + r21 * r21 * iy + r22 * r22 * iz


@wp.func
def entries_f64(inv_cov: wp.array2d(dtype=Any), i: int):
    """The 6 entries ``(xx, xy, xz, yy, yz, zz)`` of row ``i`` in float64."""
    return (wp.float64(inv_cov[i, 0]), wp.float64(inv_cov[i, 1]), wp.float64(inv_cov[i, 2]),
            wp.float64(inv_cov[i, 3]), wp.float64(inv_cov[i, 4]), wp.float64(inv_cov[i, 5]))


@wp.func
def det6(a00: wp.float64, a01: wp.float64, a02: wp.float64, a11: wp.float64, a12: wp.float64, a22: wp.float64):
    """The determinant of the symmetric 3 x 3 matrix of these upper-triangle entries."""
    return a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)


@wp.kernel(enable_backward=False)
def sqrt_det_kernel(inv_cov: wp.array2d(dtype=Any), tiny: Any, out: wp.array(dtype=Any)):
    """``sqrt(max(det A, tiny))`` of each inverse covariance A (its 6 entries), computed in float64 whatever the
    storage: the determinant of a thin Gaussian's inverse covariance cancels, and float32 would put errors of
    cond(Sigma) * 6e-8 into it."""
    i = wp.tid()
    a00, a01, a02, a11, a12, a22 = entries_f64(inv_cov, i)
    d = det6(a00, a01, a02, a11, a12, a22)
    out[i] = type(tiny)(wp.sqrt(wp.max(d, wp.float64(tiny))))


@wp.kernel(enable_backward=False)
def sqrt_det_backward_kernel(inv_cov: wp.array2d(dtype=Any), tiny: Any, grad: wp.array(dtype=Any),
                             grad_inv_cov: wp.array2d(dtype=Any)):
    """Gradient of :func:`sqrt_det_kernel` with respect to the 6 entries (each off-diagonal entry stands for
    both of its matrix entries): ``d/da sqrt(det) = det'(a) / (2 sqrt(det))``; exactly zero where the determinant
    is clamped or not finite (a dropped Gaussian's entries may be NaN: never ``0 * NaN``)."""
    i = wp.tid()
    a00, a01, a02, a11, a12, a22 = entries_f64(inv_cov, i)
    d = det6(a00, a01, a02, a11, a12, a22)
    two = wp.float64(2.0)
    zero = wp.float64(0.0)
    g = zero
    live = d >= wp.float64(tiny) and wp.isfinite(d)
    if live:
        g = wp.float64(grad[i]) / (two * wp.sqrt(d))
    grad_inv_cov[i, 0] = type(tiny)(wp.where(live, g * (a11 * a22 - a12 * a12), zero))
    grad_inv_cov[i, 1] = type(tiny)(wp.where(live, g * two * (a12 * a02 - a01 * a22), zero))
    grad_inv_cov[i, 2] = type(tiny)(wp.where(live, g * two * (a01 * a12 - a11 * a02), zero))
    grad_inv_cov[i, 3] = type(tiny)(wp.where(live, g * (a00 * a22 - a02 * a02), zero))
    grad_inv_cov[i, 4] = type(tiny)(wp.where(live, g * two * (a01 * a02 - a00 * a12), zero))
    grad_inv_cov[i, 5] = type(tiny)(wp.where(live, g * (a00 * a11 - a01 * a01), zero))


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        register(inverse_covariance_kernel, scalar,
                 {"scales": a2, "rotations": a2, "min_scale": scalar, "inv_cov": a2})
        register(sqrt_det_kernel, scalar, {"inv_cov": a2, "tiny": scalar, "out": a1})
        register(sqrt_det_backward_kernel, scalar, {"inv_cov": a2, "tiny": scalar, "grad": a1, "grad_inv_cov": a2})

_register_overloads()
