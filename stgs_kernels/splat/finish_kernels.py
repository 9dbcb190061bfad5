"""Warp kernels that finish the probabilistic splat: each voxel's occupancy ``1 - exp(log_t)`` and semantics
``(sum p c) / (sum p)`` from its splatted sums (a fallback row where ``sum p`` is at most ``eps``), and their
gradient back to those sums.

Generic in the float type (float32 in production, float64 for gradient checks).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .._overloads import SCALARS, register


@wp.func
def channel_block(tid: int, width: int, per_thread: int):
    """Thread ``tid`` of a launch over rows of ``width`` channels cut into blocks of ``per_thread``, the block
    fastest -> ``(row, c0, c1)``: its row and its channels ``c0 .. c1 - 1`` (a row has at least one block)."""
    blocks = wp.max((width + per_thread - 1) / per_thread, 1)
    row = tid / blocks
    c0 = (tid - row * blocks) * per_thread
    return row, c0, wp.min(c0 + per_thread, width)


@wp.kernel(enable_backward=False)
def probabilistic_finish_kernel(
    lin: wp.array2d(dtype=Any),
    log_t: wp.array(dtype=Any),
    eps: Any,
    fallback: wp.array(dtype=Any),
    per_thread: int,
    first: int,
    occupancy: wp.array(dtype=Any),
    semantics: wp.array2d(dtype=Any),
):
    """The probabilistic mode's outputs from a voxel's sums (``lin`` rows ``(sum p c, sum p, sum g)``):
    ``occupancy = 1 - exp(log_t)``, ``semantics = (sum p c) / sum p`` where ``sum p > eps``, else ``fallback``
    (``[C]``), or ``1 / C`` where ``fallback`` is empty. Thread ``tid`` -> (voxel, block of ``per_thread``
    channels), the block fastest: with one channel per thread (the GPU) neighbouring threads read and write
    neighbouring elements of a voxel's row; with all C (the CPU) a thread does its whole voxel. The
    thread of each voxel's first block writes its occupancy. Thread i is ``wp.tid() + first``."""
    n_chan = semantics.shape[1]
    v, c0, c1 = channel_block(wp.tid() + first, n_chan, per_thread)
    one = type(eps)(1.0)
    if c0 == 0:
        occupancy[v] = one - wp.exp(log_t[v])
    den = lin[v, n_chan]
    if den > eps:
        inv = one / den
        for c in range(c0, c1):
            semantics[v, c] = lin[v, c] * inv
    elif fallback.shape[0] > 0:
        for c in range(c0, c1):
            semantics[v, c] = fallback[c]
    else:
        uniform = one / type(eps)(n_chan)
        for c in range(c0, c1):
            semantics[v, c] = uniform


@wp.kernel(enable_backward=False)
def probabilistic_finish_backward_kernel(
    lin: wp.array2d(dtype=Any),
    log_t: wp.array(dtype=Any),
    eps: Any,
    grad_occupancy: wp.array(dtype=Any),
    grad_semantics: wp.array2d(dtype=Any),
    grad_sums: wp.array2d(dtype=Any),
    per_thread: int,
    first: int,
    grad_lin: wp.array2d(dtype=Any),
    grad_log_t: wp.array(dtype=Any),
):
    """Gradient of :func:`probabilistic_finish_kernel`: ``d log_t = -exp(log_t) d occupancy``; where
    ``sum p > eps``, ``d (sum p c) = d semantics / sum p`` and ``d sum p = -sum_c d semantics_c (sum p c) /
    (sum p)^2``; zero elsewhere and for the ``sum g`` channel. Where ``grad_sums`` (``[V, C + 2]``, the gradient
    the sums themselves get, as outputs; or empty) is given, it is added. ``grad_lin`` may be wider than the
    ``C + 2`` sums (the splat backward's padded rows): its channels past them are stored as zeros. Thread ``tid``
    -> (voxel, block of ``per_thread`` of ``grad_lin``'s channels), the block fastest, as in the forward: with one
    channel per thread (the GPU) neighbouring threads read and write neighbouring elements of a voxel's rows;
    with all of them (the CPU) a thread does its whole voxel. The thread whose block holds channel C sums over
    every channel for ``d sum p``; the first block's thread writes ``d log_t``. Thread i is ``wp.tid() +
    first``."""
    n_chan = grad_semantics.shape[1]
    v, c0, c1 = channel_block(wp.tid() + first, grad_lin.shape[1], per_thread)
    zero = type(eps)(0.0)
    one = type(eps)(1.0)
    if c0 == 0:
        grad_log_t[v] = -wp.exp(log_t[v]) * grad_occupancy[v]
    den = lin[v, n_chan]
    counts = den > eps
    inv = wp.where(counts, one / den, zero)
    added = grad_sums.shape[0] > 0
    for c in range(c0, c1):
        g = zero
        if c < n_chan:
            g = grad_semantics[v, c] * inv
        elif c == n_chan and counts:
            for k in range(n_chan):
                g -= grad_semantics[v, k] * lin[v, k]
            g *= inv * inv
        if added and c < n_chan + 2:
            g += grad_sums[v, c]
        grad_lin[v, c] = g


def _register_overloads() -> None:
    """Instantiate every generic kernel for float32 and float64 (see ``stgs_kernels._overloads``)."""
    for scalar in SCALARS:
        a1 = wp.array(dtype=scalar)
        a2 = wp.array2d(dtype=scalar)
        register(probabilistic_finish_kernel, scalar,
                 {"lin": a2, "log_t": a1, "eps": scalar, "fallback": a1, "per_thread": int, "occupancy": a1,
                  "semantics": a2})
        register(probabilistic_finish_backward_kernel, scalar,
                 {"lin": a2, "log_t": a1, "eps": scalar, "grad_occupancy": a1, "grad_semantics": a2,
                  "grad_sums": a2, "per_thread": int, "grad_lin": a2, "grad_log_t": a1})

_register_overloads()
