"""Pictures without extra dependencies: PNG writing, camera mosaics, bird's-eye views of label grids."""

from __future__ import annotations

import struct
import zlib
from typing import Sequence

import torch

from stgs_kernels.render import DEFAULT_PALETTE

from .classes import EMPTY


def write_png(path: str, image: torch.Tensor) -> None:
    """Write ``[H, W, 3]`` (or ``[3, H, W]``) floats in [0, 1] as an 8-bit RGB PNG."""
    if image.dim() == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
        image = image.permute(1, 2, 0)
    if image.dim() != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must be [H, W, 3] or [3, H, W], got {tuple(image.shape)}")
    data = (image.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
    h, w, _ = data.shape
    raw = b"".join(b"\x00" + data[y].tobytes() for y in range(h))

    def chunk(tag: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + tag + body + struct.pack(">I", zlib.crc32(tag + body) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    with open(path, "wb") as fh:
        fh.write(png)


def camera_mosaic(images: torch.Tensor, order: Sequence[int] = (5, 0, 1, 4, 3, 2)) -> torch.Tensor:
    """``[N, 3, H, W]`` surround images -> ``[2H, 3W, 3]`` (front-left, front, front-right over the back row
    for the ring of :class:`stgs.data.SyntheticWorld`; any N with a matching ``order``)."""
    tiles = [images[n].permute(1, 2, 0) for n in order]
    half = len(tiles) // 2
    return torch.cat([torch.cat(tiles[:half], 1), torch.cat(tiles[half:2 * half], 1)], 0)


def birds_eye(labels: torch.Tensor, empty_class: int = EMPTY, palette=DEFAULT_PALETTE) -> torch.Tensor:
    """``[X, Y, Z]`` labels -> ``[Y, X, 3]`` image of the highest non-empty voxel per column (x to the right,
    y up), darker where lower."""
    X, Y, Z = labels.shape
    occ = labels != empty_class
    z = torch.arange(Z, device=labels.device).expand(X, Y, Z)
    top = torch.where(occ, z, torch.full_like(z, -1)).amax(-1)  # [X, Y]
    cls = labels.gather(-1, top.clamp_min(0)[..., None])[..., 0]
    pal = torch.tensor(palette, dtype=torch.float32, device=labels.device)
    img = pal[cls] * (0.5 + 0.5 * (top.float() + 1) / Z)[..., None]
    img = torch.where((top >= 0)[..., None], img, torch.ones_like(img))
    return img.permute(1, 0, 2).flip(0)


def line_plot(values: Sequence[float], height: int = 160, width: int = 480) -> torch.Tensor:
    """A ``[height, width, 3]`` picture of a curve (e.g. the training loss), log-free, with a light grid."""
    img = torch.ones(height, width, 3)
    img[:: max(1, height // 4)] = 0.9
    img[:, :: max(1, width // 8)] = 0.9
    if len(values) == 0:
        return img
    v = torch.tensor([float(x) for x in values])
    lo, hi = float(v.min()), float(v.max())
    span = hi - lo if hi > lo else 1.0
    xs = torch.linspace(0, width - 1, len(v)) if len(v) > 1 else torch.tensor([0.0])
    ys = (height - 1) - (v - lo) / span * (height - 1)
    # draw segments densely
    for i in range(max(1, len(v) - 1)):
        j = min(i + 1, len(v) - 1)
        for s in torch.linspace(0, 1, 32):
            x = int((xs[i] + (xs[j] - xs[i]) * s).round())
            y = int((ys[i] + (ys[j] - ys[i]) * s).round())
            img[max(0, y - 1):y + 2, max(0, x - 1):x + 2] = torch.tensor([0.1, 0.3, 0.8])
    return img


def chase_camera(image_size=(240, 360), position=(-32.0, 0.0, 26.0), target=(12.0, 0.0, -2.0), fov_deg=60.0):
    """``lidar2img [4, 4]`` of a virtual camera behind and above the ego looking at ``target``."""
    H, W = image_size
    p = torch.tensor(position, dtype=torch.float64)
    fwd = torch.nn.functional.normalize(torch.tensor(target, dtype=torch.float64) - p, dim=0)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    right = torch.nn.functional.normalize(torch.linalg.cross(fwd, up), dim=0)
    down = torch.linalg.cross(fwd, right)
    E = torch.eye(4, dtype=torch.float64)
    E[:3, :3] = torch.stack([right, down, fwd])
    E[:3, 3] = -E[:3, :3] @ p
    f = 0.5 * W / torch.tan(torch.tensor(fov_deg / 2 * 3.141592653589793 / 180, dtype=torch.float64))
    K = torch.tensor([[f, 0, W / 2, 0], [0, f, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    return (K @ E).float()


def occupancy_render(labels: torch.Tensor, grid, image_size=(240, 360)) -> torch.Tensor:
    """``[X, Y, Z]`` labels -> ``[H, W, 3]`` ray-cast 3D view from :func:`chase_camera`."""
    from stgs_kernels.render import render_voxels

    cam = chase_camera(image_size)[None, None]
    out = render_voxels(labels[None].cpu(), grid, cam, image_size, fog=400.0)
    return out["image"][0, 0].permute(1, 2, 0)
