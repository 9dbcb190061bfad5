"""Warp kernels for the inverse covariances of Gaussians: ``A = R diag(1/s^2) R^T`` from scales and
quaternions (with which Gaussians count, the normaliser and the cube radius in the same pass:
``gaussian_covariance_kernel``), and the probabilistic mode's normaliser ``|A|^(1/2)`` of a given ``A`` with its
gradient.

``A`` is stored as its 6 unique entries ``(xx, xy, xz, yy, yz, zz)``. Every kernel is generic in the float
type (float32 in production, float64 for gradient checks).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..constants import MAX_SCALE, QUAT_EPS


@wp.func
def unit_quaternion(qw: Any, qx: Any, qy: Any, qz: Any):
    """(w, x, y, z) of the quaternion normalised, its norm and whether it counts (a norm past QUAT_EPS; else the
    identity (1, 0, 0, 0) stands in, with a norm of 1). Safe under Warp's adjoints: no division by 0 and no sqrt
    of 0 (whose adjoint would be infinite, and 0 * inf = NaN for a zero quaternion)."""
    one = type(qw)(1.0)
    zero = type(qw)(0.0)
    # a quaternion whose squares would overflow (float32's do from a norm of about 2e19) or underflow is
    # divided by its largest component first; the normalised result is the same, and others are taken as they
    # are (the same rounding as a plain normalisation)
    big = wp.max(wp.max(wp.abs(qw), wp.abs(qx)), wp.max(wp.abs(qy), wp.abs(qz)))
    rescale = big > type(qw)(1.0e15) or (big < type(qw)(1.0e-15) and big > zero)
    unit = wp.where(rescale, big, one)
    qw = qw / unit
    qx = qx / unit
    qy = qy / unit
    qz = qz / unit
    norm2 = qw * qw + qx * qx + qy * qy + qz * qz
    root = wp.sqrt(wp.where(norm2 > zero, norm2, one))
    valid = norm2 > zero and unit * root > type(qw)(QUAT_EPS)  # the norm, past eps
    safe = wp.where(valid, root, one)
    return (wp.where(valid, qw / safe, one), wp.where(valid, qx / safe, zero), wp.where(valid, qy / safe, zero),
            wp.where(valid, qz / safe, zero), wp.where(valid, unit * root, one), valid)


@wp.func
def rotation_matrix(w: Any, x: Any, y: Any, z: Any):
    """The rotation matrix of the unit quaternion (w, x, y, z)."""
    one = type(w)(1.0)
    two = type(w)(2.0)
    return wp.matrix(one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
                     two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
                     two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y), shape=(3, 3))


@wp.func
def inverse_covariance_entries(sx: Any, sy: Any, sz: Any, qw: Any, qx: Any, qy: Any, qz: Any, min_scale: Any):
    """The 6 entries of ``A = R diag(1/s^2) R^T``, R from the normalised quaternion (w, x, y, z)
    (:func:`unit_quaternion`), s clamped to [min_scale, MAX_SCALE]; then the clamped scales."""
    one = type(min_scale)(1.0)
    top = type(min_scale)(MAX_SCALE)
    sx = wp.min(wp.max(sx, min_scale), top)
    sy = wp.min(wp.max(sy, min_scale), top)
    sz = wp.min(wp.max(sz, min_scale), top)
    w, x, y, z, norm, valid = unit_quaternion(qw, qx, qy, qz)
    R = rotation_matrix(w, x, y, z)
    r00 = R[0, 0]
    r01 = R[0, 1]
    r02 = R[0, 2]
    r10 = R[1, 0]
    r11 = R[1, 1]
    r12 = R[1, 2]
    r20 = R[2, 0]
    r21 = R[2, 1]
    r22 = R[2, 2]
    ix = one / (sx * sx)
    iy = one / (sy * sy)
    iz = one / (sz * sz)
    return (r00 * r00 * ix + r01 * r01 * iy + r02 * r02 * iz,
            r00 * r10 * ix + r01 * r11 * iy + r02 * r12 * iz,
            r00 * r20 * ix + r01 * r21 * iy + r02 * r22 * iz,
            r10 * r10 * ix + r11 * r11 * iy + r12 * r12 * iz,
            r10 * r20 * ix + r11 * r21 * iy + r12 * r22 * iz,
            r20 * r20 * ix + r21 * r21 * iy + r22 * r22 * iz,
            sx, sy, sz)


@wp.func
def store_entries(inv_cov: wp.array2d(dtype=Any), i: int, a0: Any, a1: Any, a2: Any, a3: Any, a4: Any, a5: Any):
    """Row ``i`` of ``inv_cov`` set to the 6 entries."""
    inv_cov[i, 0] = a0
    inv_cov[i, 1] = a1
    inv_cov[i, 2] = a2
    inv_cov[i, 3] = a3
    inv_cov[i, 4] = a4
    inv_cov[i, 5] = a5


@wp.kernel
def gaussian_covariance_kernel(
    means: wp.array2d(dtype=Any),
    scales: wp.array2d(dtype=Any),
    rotations: wp.array2d(dtype=Any),
    flags: wp.array(dtype=wp.bool),
    min_scale: Any,
    inv_cov: wp.array2d(dtype=Any),
    norm: wp.array(dtype=Any),
    radius: wp.array2d(dtype=Any),
    valid: wp.array(dtype=wp.bool),
):
    """Gaussian i of ``means [N, 3]``, ``scales [N, 3]``, ``rotations [N, 4]``: whether it counts (``flags[i]``, or
    with ``flags`` empty every value of its mean, scales and rotation finite, then stored in ``valid``, unless
    that is empty); its inverse covariance's entries ``inv_cov [N, 6]`` (:func:`inverse_covariance_entries`; a
    Gaussian that does not count gets that of unit scales and the identity, so that its zero gradients stay
    finite); and where those arrays are not empty, the probabilistic normaliser ``norm [N] = |Sigma|^-1/2 = 1 /
    (sx sy sz)`` and the cube support's radius ``radius [N, 3]``, both of the clamped scales. Launched with
    ``adjoint`` (``flags`` given, ``valid`` empty), it adds the gradients of the scales and rotations, zero for a
    Gaussian that does not count."""
    i = wp.tid()
    ok = True
    if flags.shape[0] > 0:
        ok = flags[i]
    else:
        ok = (wp.isfinite(means[i, 0]) and wp.isfinite(means[i, 1]) and wp.isfinite(means[i, 2])
              and wp.isfinite(scales[i, 0]) and wp.isfinite(scales[i, 1]) and wp.isfinite(scales[i, 2])
              and wp.isfinite(rotations[i, 0]) and wp.isfinite(rotations[i, 1]) and wp.isfinite(rotations[i, 2])
              and wp.isfinite(rotations[i, 3]))
    if valid.shape[0] > 0:
        valid[i] = ok
    one = type(min_scale)(1.0)
    zero = type(min_scale)(0.0)
    a0, a1, a2, a3, a4, a5, sx, sy, sz = inverse_covariance_entries(
        wp.where(ok, scales[i, 0], one), wp.where(ok, scales[i, 1], one), wp.where(ok, scales[i, 2], one),
        wp.where(ok, rotations[i, 0], zero), wp.where(ok, rotations[i, 1], zero), wp.where(ok, rotations[i, 2], zero),
        wp.where(ok, rotations[i, 3], zero), min_scale)  # the zero quaternion counts as the identity
    store_entries(inv_cov, i, a0, a1, a2, a3, a4, a5)
    if norm.shape[0] > 0:
        norm[i] = one / (sx * sy * sz)
    if radius.shape[0] > 0:
        radius[i, 0] = sx
        radius[i, 1] = sy
        radius[i, 2] = sz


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
        register(gaussian_covariance_kernel, scalar,
                 {"means": a2, "scales": a2, "rotations": a2, "min_scale": scalar, "inv_cov": a2, "norm": a1,
                  "radius": a2})
        register(sqrt_det_kernel, scalar, {"inv_cov": a2, "tiny": scalar, "out": a1})
        register(sqrt_det_backward_kernel, scalar, {"inv_cov": a2, "tiny": scalar, "grad": a1, "grad_inv_cov": a2})

_register_overloads()
