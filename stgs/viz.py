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
