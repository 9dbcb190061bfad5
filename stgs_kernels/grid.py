"""The voxel grid every kernel renders into."""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import torch

# voxels per axis the kernels address (int32 coordinates, with room for a neighbour offset past either end)
MAX_AXIS_VOXELS = 2 ** 31 - 1 - 1024


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """An axis-aligned voxel grid.

    Voxel ``(i, j, k)`` has its centre at ``origin + (index + 0.5) * voxel_size`` and the grid is stored
    with the index order x, y, z, z fastest in memory (shape ``(X, Y, Z)``).

    Args:
        origin: the grid's minimum corner ``(x, y, z)`` in metres (``pc_range[:3]``).
        voxel_size: edge length of a cubic voxel in metres, > 0.
        shape: number of voxels ``(X, Y, Z)``, each >= 1 and at most :data:`MAX_AXIS_VOXELS`.
    """

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]

    def __post_init__(self) -> None:
        origin = tuple(float(v) for v in self.origin)
        shape = tuple(self.shape)
        if len(origin) != 3:
            raise ValueError(f"GridSpec: origin must have 3 entries, got {len(origin)}")
        if len(shape) != 3 or any(isinstance(s, bool) or int(s) != s for s in shape):
            raise ValueError(f"GridSpec: shape must be 3 integers, got {self.shape!r}")
        shape = tuple(int(s) for s in shape)
        if any(s < 1 for s in shape):
            raise ValueError(f"GridSpec: every entry of shape must be >= 1, got {shape}")
        if any(s > MAX_AXIS_VOXELS for s in shape):
            raise ValueError(f"GridSpec: every entry of shape must be at most {MAX_AXIS_VOXELS} (the kernels' "
                             f"32-bit voxel coordinates), got {shape}")
        voxel = float(self.voxel_size)
        if not voxel > 0.0 or voxel == float("inf"):
            raise ValueError(f"GridSpec: voxel_size must be a positive finite number, got {self.voxel_size!r}")
        if any(v != v or abs(v) == float("inf") for v in origin):
            raise ValueError(f"GridSpec: origin must be finite, got {origin}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "voxel_size", voxel)

    @classmethod
    def from_pc_range(cls, pc_range: Sequence[float], voxel_size: float) -> "GridSpec":
        """Grid covering ``pc_range = [x_min, y_min, z_min, x_max, y_max, z_max]`` with cubic voxels.

        Each extent must be a whole number of voxels (to within 1e-6 of a voxel).
        """
        if len(pc_range) != 6:
            raise ValueError(f"GridSpec.from_pc_range: pc_range must have 6 entries, got {len(pc_range)}")
        if not all(math.isfinite(float(v)) for v in pc_range):
            raise ValueError(f"GridSpec.from_pc_range: pc_range must be 6 finite numbers, got {list(pc_range)}")
        if not (float(voxel_size) > 0.0 and math.isfinite(float(voxel_size))):
            raise ValueError(f"GridSpec.from_pc_range: voxel_size must be a positive finite number, got "
                             f"{voxel_size!r}")
        shape = []
        for axis in range(3):
            n = (pc_range[axis + 3] - pc_range[axis]) / voxel_size
            if abs(n - round(n)) > 1e-6 or round(n) < 1:
                raise ValueError(
                    f"GridSpec.from_pc_range: extent of axis {'xyz'[axis]} ({pc_range[axis + 3] - pc_range[axis]}) "
                    f"is not a positive whole number of voxels of {voxel_size}"
                )
            shape.append(int(round(n)))
        return cls(origin=tuple(pc_range[:3]), voxel_size=voxel_size, shape=tuple(shape))

    @property
    def num_voxels(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def pc_range(self) -> tuple[float, ...]:
        return tuple(self.origin) + tuple(o + n * self.voxel_size for o, n in zip(self.origin, self.shape))

    def centers(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """Voxel centres as a ``[X, Y, Z, 3]`` tensor (metres)."""
        axes = [
            (torch.arange(n, device=device, dtype=torch.float64) + 0.5) * self.voxel_size + o
            for o, n in zip(self.origin, self.shape)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).to(dtype)
