"""Concrete float32 / float64 instances of the generic Warp kernels (no torch here: kernel modules use it).

Kernel modules register every instance at import (so that ahead-of-time compilation and first calls see
the same set); op modules launch the instance directly, which lets them pass cheap array descriptors
instead of ``wp.array`` objects that Warp would inspect to pick an overload.
"""

from __future__ import annotations

import warp as wp

SCALARS = (wp.float32, wp.float64)
# storage types of inputs that kernels read in half precision and compute with in float32 (the sampling
# features): such instances are registered under the key (wp.float32, storage)
HALF_STORAGE = (wp.float16, wp.bfloat16)
_table: dict = {}


def register(kernel, scalar, arg_types: dict) -> None:
    """Instantiate ``kernel`` with the given argument types (those left out must be concrete already), under
    ``scalar`` (``wp.float32`` / ``wp.float64``, or ``(wp.float32, storage)`` for half-precision storage)."""
    _table[(kernel.key, scalar)] = wp.overload(kernel, arg_types)


def concrete(kernel, scalar):
    """The instance of ``kernel`` registered under ``scalar`` (see :func:`register`)."""
    return _table[(kernel.key, scalar)]
