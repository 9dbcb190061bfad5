"""Warp kernel of the voxel ray caster: every pixel of every camera marches through a labelled voxel grid
(Amanatides-Woo traversal) to the first non-empty voxel.

Layouts: labels [B, X*Y*Z] int32 (z fastest), inv_cams [B*N, 16] (inverse lidar2img, row-major),
outputs depth [B*N, H*W] (the camera depth of the hit, 0 where none), hit [B*N, H*W] int32 (class, -1 where
none), face [B*N, H*W] int32 (axis 0/1/2 of the face the ray entered through, -1 where none) and
cell [B*N, H*W] int32 (linear voxel index of the hit, -1 where none).
"""

from __future__ import annotations

import warp as wp

from ..grid_kernels import Grid32, cell_index, in_grid


@wp.func
def slab(o: float, d: float, lo: float, hi: float, t0: float, t1: float):
    """Clip the ray interval (t0, t1) to the slab lo <= o + t d <= hi of one axis."""
    if wp.abs(d) < 1e-12:
        if o < lo or o > hi:
            return 1.0, 0.0  # empty interval
        return t0, t1
    a = (lo - o) / d
    b = (hi - o) / d
    return wp.max(t0, wp.min(a, b)), wp.min(t1, wp.max(a, b))


@wp.kernel(enable_backward=False)
def raycast_kernel(
    labels: wp.array2d(dtype=wp.int32),
    inv_cams: wp.array2d(dtype=wp.float32),
    num_cams: int,
    height: int,
    width: int,
    grid: Grid32,
    empty_class: int,
    max_depth: float,
    first: int,
    depth: wp.array2d(dtype=wp.float32),
    hit: wp.array2d(dtype=wp.int32),
    face: wp.array2d(dtype=wp.int32),
    cell: wp.array2d(dtype=wp.int32),
):
    """One thread per pixel of every camera: march the ray through the voxel grid to the first voxel whose label
    is not ``empty_class``, storing its depth, label, entry face and cell (thread i is ``wp.tid() + first``)."""
    tid = wp.tid() + first  # each pixel's outputs stored by its thread
    ox = grid.origin[0]
    oy = grid.origin[1]
    oz = grid.origin[2]
    voxel = grid.voxel[0]  # cubic
    nx = grid.shape[0]
    ny = grid.shape[1]
    nz = grid.shape[2]
    per_image = height * width
    image = tid / per_image
    pix = tid - image * per_image
    b = image / num_cams
    v = pix / width
    u = pix - v * width
    # ray: x(t) = C + t D with C the camera centre and D = inv(M)[:3, :3] (u, v, 1); t is the camera depth
    pu = float(u) + 0.5
    pv = float(v) + 0.5
    cx = inv_cams[image, 3]
    cy = inv_cams[image, 7]
    cz = inv_cams[image, 11]
    dx = inv_cams[image, 0] * pu + inv_cams[image, 1] * pv + inv_cams[image, 2]
    dy = inv_cams[image, 4] * pu + inv_cams[image, 5] * pv + inv_cams[image, 6]
    dz = inv_cams[image, 8] * pu + inv_cams[image, 9] * pv + inv_cams[image, 10]
    hx = ox + voxel * float(nx)
    hy = oy + voxel * float(ny)
    hz = oz + voxel * float(nz)
    t0, t1 = slab(cx, dx, ox, hx, 1e-6, max_depth)
    t0, t1 = slab(cy, dy, oy, hy, t0, t1)
    t0, t1 = slab(cz, dz, oz, hz, t0, t1)
    depth[image, pix] = 0.0
    hit[image, pix] = -1
    face[image, pix] = -1
    cell[image, pix] = -1
    if t0 >= t1:
        return
    # entry point, nudged inside, and its voxel
    t = t0
    px = cx + t * dx
    py = cy + t * dy
    pz = cz + t * dz
    ix = wp.clamp(int(wp.floor((px - ox) / voxel)), 0, nx - 1)
    iy = wp.clamp(int(wp.floor((py - oy) / voxel)), 0, ny - 1)
    iz = wp.clamp(int(wp.floor((pz - oz) / voxel)), 0, nz - 1)
    # the entry face: the axis whose slab bound set t0 (when the camera is outside the grid)
    entered = int(-1)
    if t0 > 1e-6:
        ex = wp.min(wp.abs(px - ox), wp.abs(px - hx))
        ey = wp.min(wp.abs(py - oy), wp.abs(py - hy))
        ez = wp.min(wp.abs(pz - oz), wp.abs(pz - hz))
        entered = 0
        if ey < ex and ey <= ez:
            entered = 1
        if ez < ex and ez < ey:
            entered = 2
    sx = 1
    sy = 1
    sz = 1
    if dx < 0.0:
        sx = -1
    if dy < 0.0:
        sy = -1
    if dz < 0.0:
        sz = -1
    inf = 1.0e30
    tdx = inf
    tdy = inf
    tdz = inf
    tmx = inf
    tmy = inf
    tmz = inf
    if wp.abs(dx) > 1e-12:
        tdx = voxel / wp.abs(dx)
        nxt = ox + voxel * float(ix + wp.max(sx, 0))
        tmx = (nxt - cx) / dx
    if wp.abs(dy) > 1e-12:
        tdy = voxel / wp.abs(dy)
        nyt = oy + voxel * float(iy + wp.max(sy, 0))
        tmy = (nyt - cy) / dy
    if wp.abs(dz) > 1e-12:
        tdz = voxel / wp.abs(dz)
        nzt = oz + voxel * float(iz + wp.max(sz, 0))
        tmz = (nzt - cz) / dz
    for _step in range(nx + ny + nz + 3):
        lin = cell_index(grid, ix, iy, iz)
        c = labels[b, lin]
        if c != empty_class:
            depth[image, pix] = t
            hit[image, pix] = c
            face[image, pix] = entered
            cell[image, pix] = lin
            return
        # step to the next voxel along the axis whose boundary comes first
        if tmx <= tmy and tmx <= tmz:
            t = tmx
            tmx += tdx
            ix += sx
            entered = 0
        elif tmy <= tmz:
            t = tmy
            tmy += tdy
            iy += sy
            entered = 1
        else:
            t = tmz
            tmz += tdz
            iz += sz
            entered = 2
        if not in_grid(grid, ix, iy, iz) or t > t1:
            return
