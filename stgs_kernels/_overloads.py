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


def register(kernel, scalar, arg_types: dict, half_storage=()) -> None:
    """Instantiate ``kernel`` with the given argument types (those left out must be concrete already), under
    ``scalar`` (``wp.float32`` or ``wp.float64``). ``half_storage`` names an array argument (or a tuple of them)
    that may also be stored in float16 / bfloat16: with float32, those instances are registered too, under
    ``(wp.float32, storage)``, every named argument in that storage type."""
    _table[(kernel.key, scalar)] = wp.overload(kernel, arg_types)
    names = (half_storage,) if isinstance(half_storage, str) else tuple(half_storage)
    if names and scalar == wp.float32:
        for storage in HALF_STORAGE:
            halves = {name: wp.array(dtype=storage, ndim=arg_types[name].ndim) for name in names}
            _table[(kernel.key, (scalar, storage))] = wp.overload(kernel, {**arg_types, **halves})


def concrete(kernel, scalar):
    """The instance of ``kernel`` registered under ``scalar`` (see :func:`register`)."""
    return _table[(kernel.key, scalar)]
