"""Pure-torch twin of the ray caster: every ray against every occupied voxel's box (slab test), first hit.

Exact but O(rays x occupied voxels); for tests on small scenes.
"""

from __future__ import annotations

import torch

from ..grid import GridSpec


def raycast(labels: torch.Tensor, grid: GridSpec, lidar2img: torch.Tensor, image_size, empty_class: int = 17,
            max_depth: float = 300.0):
    """labels ``[X, Y, Z]``, lidar2img ``[N, 4, 4]`` -> depth ``[N, H, W]`` (0 none), label (-1 none),
    face axis (-1 none)."""
    H, W = image_size
    N = lidar2img.shape[0]
    inv = torch.linalg.inv(lidar2img.double())
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5, torch.arange(W, dtype=torch.float64) + 0.5,
                          indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)  # [R, 3]
    occ = (labels != empty_class).nonzero()  # [V, 3]
    lo = torch.tensor(grid.origin, dtype=torch.float64) + occ.double() * grid.voxel_size
    hi = lo + grid.voxel_size
    depth = torch.zeros(N, H * W, dtype=torch.float64)
    label = torch.full((N, H * W), -1, dtype=torch.long)
    face = torch.full((N, H * W), -1, dtype=torch.long)
    for n in range(N):
        c = inv[n, :3, 3]
        d = pix @ inv[n, :3, :3].T  # [R, 3]
        with torch.no_grad():
            safe = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
            a = (lo[None] - c) / safe[:, None]  # [R, V, 3]
            b = (hi[None] - c) / safe[:, None]
            tmin = torch.minimum(a, b)
            tmax = torch.maximum(a, b)
            t_in, axis = tmin.max(-1)
            t_out = tmax.min(-1).values
            ok = (t_in < t_out) & (t_out > 1e-6) & (t_in < max_depth)
            t_in = torch.where(ok, t_in.clamp_min(1e-6), torch.full_like(t_in, float("inf")))
            best, idx = t_in.min(-1)
        found = torch.isfinite(best)
        depth[n] = torch.where(found, best, torch.zeros_like(best))
        label[n] = torch.where(found, labels[occ[idx, 0], occ[idx, 1], occ[idx, 2]].long(), label[n])
        face[n] = torch.where(found, axis.gather(1, idx[:, None])[:, 0], face[n])
    return depth.reshape(N, H, W), label.reshape(N, H, W), face.reshape(N, H, W)
