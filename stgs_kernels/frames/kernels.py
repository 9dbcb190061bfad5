"""Warp kernels of the Gaussian frame offsets ``R(q) (s * p)``: points of a Gaussian's own frame, scaled by its
scales and rotated by its quaternion into the frame its mean lives in.

Layouts (contiguous, flattened by the op): ``local [G * M, 3]`` (M points a Gaussian, point-major), ``scales
[G, 3]``, ``rotations [G, 4]`` ``(w, x, y, z)``, ``out [G * M, 3]``. The quaternion is normalised as the splat's
covariance kernel normalises it (``splat.covariance_kernels.unit_quaternion``): one of norm below 1e-12, or zero,
counts as the identity and gets no gradient.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from ..splat.covariance_kernels import rotation_matrix, unit_quaternion


@wp.func
def gaussian_rotation(rotations: wp.array2d(dtype=Any), g: int):
    """Gaussian g's quaternion normalised (``covariance_kernels.unit_quaternion``, as the splat reads it): (w, x,
    y, z, its norm, whether it counts)."""
    return unit_quaternion(rotations[g, 0], rotations[g, 1], rotations[g, 2], rotations[g, 3])


@wp.kernel(enable_backward=False)
def frame_offsets_kernel(local: wp.array2d(dtype=Any), scales: wp.array2d(dtype=Any),
                         rotations: wp.array2d(dtype=Any), points_per_gaussian: int, first: int,
                         out: wp.array2d(dtype=Any)):
    """out[i] = R(q_g) (s_g * local[i]) for point i of Gaussian g = i / M; thread i is ``wp.tid() + first``."""
    i = wp.tid() + first
    g = i / points_per_gaussian
    w, x, y, z, norm, ok = gaussian_rotation(rotations, g)
    R = rotation_matrix(w, x, y, z)
    p = wp.vector(scales[g, 0] * local[i, 0], scales[g, 1] * local[i, 1], scales[g, 2] * local[i, 2])
    v = R @ p
    out[i, 0] = v[0]
    out[i, 1] = v[1]
    out[i, 2] = v[2]


@wp.kernel(enable_backward=False)
def frame_offsets_backward_kernel(local: wp.array2d(dtype=Any), scales: wp.array2d(dtype=Any),
                                  rotations: wp.array2d(dtype=Any), grad_out: wp.array2d(dtype=Any),
                                  points_per_gaussian: int, need_local: int, first: int,
                                  grad_local: wp.array2d(dtype=Any), grad_scales: wp.array2d(dtype=Any),
                                  grad_rotations: wp.array2d(dtype=Any)):
    """Gradients of ``frame_offsets_kernel``: thread g (``wp.tid() + first``) walks Gaussian g's M points and
    stores dL/dlocal of each (with ``need_local``), dL/dscales and dL/drotations of the Gaussian (every element of
    the latter two; a quaternion counted as the identity gets 0)."""
    g = wp.tid() + first
    w, x, y, z, norm, ok = gaussian_rotation(rotations, g)
    R = rotation_matrix(w, x, y, z)
    zero = rotations.dtype(0.0)
    s = wp.vector(scales[g, 0], scales[g, 1], scales[g, 2])
    gs = wp.vector(zero, zero, zero)
    GR = wp.matrix(zero, zero, zero, zero, zero, zero, zero, zero, zero, shape=(3, 3))  # dL/dR
    for m in range(points_per_gaussian):
        i = g * points_per_gaussian + m
        go = wp.vector(grad_out[i, 0], grad_out[i, 1], grad_out[i, 2])
        p = wp.vector(local[i, 0], local[i, 1], local[i, 2])
        sp = wp.cw_mul(s, p)
        GR += wp.outer(go, sp)
        t = wp.transpose(R) @ go  # dL/d(s * p)
        gs += wp.cw_mul(t, p)
        if need_local != 0:
            grad_local[i, 0] = t[0] * s[0]
            grad_local[i, 1] = t[1] * s[1]
            grad_local[i, 2] = t[2] * s[2]
    grad_scales[g, 0] = gs[0]
    grad_scales[g, 1] = gs[1]
    grad_scales[g, 2] = gs[2]
    gw = zero
    gx = zero
    gy = zero
    gz = zero
    if ok:
        two = rotations.dtype(2.0)
        # dL/d(unit quaternion): each entry of R is quadratic in (w, x, y, z)
        gw = two * (z * (GR[1, 0] - GR[0, 1]) + y * (GR[0, 2] - GR[2, 0]) + x * (GR[2, 1] - GR[1, 2]))
        gx = two * (y * (GR[0, 1] + GR[1, 0]) + z * (GR[0, 2] + GR[2, 0]) + w * (GR[2, 1] - GR[1, 2])
                    - two * x * (GR[1, 1] + GR[2, 2]))
        gy = two * (x * (GR[0, 1] + GR[1, 0]) + z * (GR[1, 2] + GR[2, 1]) + w * (GR[0, 2] - GR[2, 0])
                    - two * y * (GR[0, 0] + GR[2, 2]))
        gz = two * (x * (GR[0, 2] + GR[2, 0]) + y * (GR[1, 2] + GR[2, 1]) + w * (GR[1, 0] - GR[0, 1])
                    - two * z * (GR[0, 0] + GR[1, 1]))
        # through the normalisation q / |q|: the component along q drops out
        d = w * gw + x * gx + y * gy + z * gz
        gw = (gw - w * d) / norm
        gx = (gx - x * d) / norm
        gy = (gy - y * d) / norm
        gz = (gz - z * d) / norm
    grad_rotations[g, 0] = gw
    grad_rotations[g, 1] = gx
    grad_rotations[g, 2] = gy
    grad_rotations[g, 3] = gz


def _register_overloads() -> None:
    """Instantiate the kernels for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        register(frame_offsets_kernel, scalar, {"local": a2, "scales": a2, "rotations": a2, "out": a2})
        register(frame_offsets_backward_kernel, scalar,
                 {"local": a2, "scales": a2, "rotations": a2, "grad_out": a2, "grad_local": a2, "grad_scales": a2,
                  "grad_rotations": a2})


_register_overloads()
