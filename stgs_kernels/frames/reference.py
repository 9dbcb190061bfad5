"""Pure-torch Gaussian frame offsets: slow, written to be obviously right; the tests' ground truth."""

from __future__ import annotations

import torch

from ..splat.reference import quaternion_to_matrix


def frame_offsets(local: torch.Tensor, scales: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """``R(q) (s * p)`` for the points ``p`` of ``local [..., M, 3]`` of Gaussians of ``scales [..., 3]`` and
    ``rotations [..., 4]`` (see :func:`stgs_kernels.frame_offsets`)."""
    R = quaternion_to_matrix(rotations)  # [..., 3, 3]
    return ((local * scales[..., None, :])[..., None, :] * R[..., None, :, :]).sum(-1)
