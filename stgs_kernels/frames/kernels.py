"""Warp kernels of the Gaussian frame offsets ``R(q) (s * p)``: points of a Gaussian's own frame, scaled by its
scales and rotated by its quaternion into the frame its mean lives in.

Layouts (contiguous, flattened by the op): ``local [G * M, 3]`` (M points a Gaussian, point-major), ``scales
[G, 3]``, ``rotations [G, 4]`` ``(w, x, y, z)``, ``out [G * M, 3]``. The quaternion is normalised as
``stgs_kernels.quaternion_to_matrix`` does: divided by its largest magnitude first (squares that cannot overflow),
and one of norm below 1e-12 (or zero) counts as the identity and gets no gradient.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register


@wp.func
def unit_quaternion(rotations: wp.array2d(dtype=Any), g: int):
    """(w, x, y, z) of Gaussian g's quaternion normalised, its norm (0 where it counts as the identity), and
    whether it is a rotation of its own (not the identity stand-in)."""
    zero = rotations.dtype(0.0)
    one = rotations.dtype(1.0)
    w = rotations[g, 0]
    x = rotations[g, 1]
    y = rotations[g, 2]
    z = rotations[g, 3]
    big = wp.max(wp.max(wp.abs(w), wp.abs(x)), wp.max(wp.abs(y), wp.abs(z)))
    safe = wp.where(big > zero, big, one)
    w = w / safe
    x = x / safe
    y = y / safe
    z = z / safe
    n = wp.sqrt(w * w + x * x + y * y + z * z)
    ok = big > zero and n * big > rotations.dtype(1e-12)
    if not ok:
        return one, zero, zero, zero, zero, False
    return w / n, x / n, y / n, z / n, n * big, True


@wp.func
def rotation(w: Any, x: Any, y: Any, z: Any):
    """The rotation matrix of the unit quaternion (w, x, y, z)."""
    one = type(w)(1.0)
    two = type(w)(2.0)
    return wp.matrix(one - two * (y * y + z * z), two * (x * y - w * z), two * (x * z + w * y),
                     two * (x * y + w * z), one - two * (x * x + z * z), two * (y * z - w * x),
                     two * (x * z - w * y), two * (y * z + w * x), one - two * (x * x + y * y), shape=(3, 3))


@wp.kernel(enable_backward=False)
def frame_offsets_kernel(local: wp.array2d(dtype=Any), scales: wp.array2d(dtype=Any),
                         rotations: wp.array2d(dtype=Any), points_per_gaussian: int, first: int,
                         out: wp.array2d(dtype=Any)):
    """out[i] = R(q_g) (s_g * local[i]) for point i of Gaussian g = i / M; thread i is ``wp.tid() + first``."""
    i = wp.tid() + first
    g = i / points_per_gaussian
    w, x, y, z, norm, ok = unit_quaternion(rotations, g)
    R = rotation(w, x, y, z)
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
    w, x, y, z, norm, ok = unit_quaternion(rotations, g)
    R = rotation(w, x, y, z)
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
