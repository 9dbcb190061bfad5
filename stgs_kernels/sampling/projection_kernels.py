"""Warp kernels of ``project_points``: each 3D point's pixel in every camera through its ``lidar2img``, with
the sampling kernels' visibility, and the gradient back to the points.

Layouts (contiguous, flattened by the op): ``points [R, 3]``, ``cams [B * N, 16]`` (row-major),
``pixels [R, N, 2]``, ``visible [R, N]`` uint8. Generic in the float type (float32 in production, float64 for
gradient checks).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register
from .kernels import LOCATE_PROJECT, locate, project


@wp.kernel(enable_backward=False)
def project_kernel(
    points: wp.array2d(dtype=Any),
    cams: wp.array2d(dtype=Any),
    rows_per_batch: int,
    num_cams: int,
    inv_w: Any,
    inv_h: Any,
    depth_eps: Any,
    first: int,
    pixels: wp.array3d(dtype=Any),
    visible: wp.array2d(dtype=wp.uint8),
):
    """pixels = (p_0, p_1) / max(p_2, eps) and the sampling kernels' visibility, per (row, camera); thread i is
    ``wp.tid() + first``."""
    tid = wp.tid() + first
    r = tid / num_cams
    n = tid - r * num_cams
    image = (r / rows_per_batch) * num_cams + n
    pu, pv, d = project(cams, image, points[r, 0], points[r, 1], points[r, 2])
    dc = wp.max(d, depth_eps)
    pixels[r, n, 0] = pu / dc
    pixels[r, n, 1] = pv / dc
    xn, yn, vis = locate(LOCATE_PROJECT, points, cams, points, r, image, 0, inv_w, inv_h, depth_eps)
    visible[r, n] = wp.uint8(0)
    if vis:
        visible[r, n] = wp.uint8(1)


@wp.kernel(enable_backward=False)
def project_backward_kernel(
    points: wp.array2d(dtype=Any),
    cams: wp.array2d(dtype=Any),
    grad_pixels: wp.array3d(dtype=Any),
    rows_per_batch: int,
    num_cams: int,
    depth_eps: Any,
    first: int,
    grad_points: wp.array2d(dtype=Any),
):
    """dL/dpoints of ``project_kernel``'s pixels, one thread per row (it owns its gradient); row i is
    ``wp.tid() + first``."""
    r = wp.tid() + first
    x = points[r, 0]
    y = points[r, 1]
    z = points[r, 2]
    g0 = type(x)(0.0)
    g1 = type(x)(0.0)
    g2 = type(x)(0.0)
    for n in range(num_cams):
        image = (r / rows_per_batch) * num_cams + n
        pu, pv, d = project(cams, image, x, y, z)
        gu = grad_pixels[r, n, 0]
        gv = grad_pixels[r, n, 1]
        if d > depth_eps:
            # u = pu / d: du/dX_j = (M[0, j] - u M[2, j]) / d
            u = pu / d
            v = pv / d
            g0 += (gu * (cams[image, 0] - u * cams[image, 8]) + gv * (cams[image, 4] - v * cams[image, 8])) / d
            g1 += (gu * (cams[image, 1] - u * cams[image, 9]) + gv * (cams[image, 5] - v * cams[image, 9])) / d
            g2 += (gu * (cams[image, 2] - u * cams[image, 10]) + gv * (cams[image, 6] - v * cams[image, 10])) / d
        else:
            # the depth is clamped to eps: a constant
            g0 += (gu * cams[image, 0] + gv * cams[image, 4]) / depth_eps
            g1 += (gu * cams[image, 1] + gv * cams[image, 5]) / depth_eps
            g2 += (gu * cams[image, 2] + gv * cams[image, 6]) / depth_eps
    grad_points[r, 0] = g0
    grad_points[r, 1] = g1
    grad_points[r, 2] = g2


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a2 = wp.array2d(dtype=scalar)
        a3 = wp.array3d(dtype=scalar)
        scalars = {"inv_w": scalar, "inv_h": scalar, "depth_eps": scalar}
        register(project_kernel, scalar, {"points": a2, "cams": a2, "pixels": a3, **scalars})
        register(project_backward_kernel, scalar,
                 {"points": a2, "cams": a2, "grad_pixels": a3, "depth_eps": scalar, "grad_points": a2})


_register_overloads()
