"""Pictures that explain themselves, with Pillow only: camera mosaics with the cameras' names, renders and bird's-eye
views of label grids under titles with a colour key of the classes shown, a loss curve with axes, and a note on the
picture where a prediction is empty.

The pieces (:func:`camera_mosaic`, :func:`birds_eye`, :func:`occupancy_render`) are ``[H, W, 3]`` float tensors;
:func:`figure` lays them out as titled panels and returns a ``PIL.Image`` that :func:`save` writes.
"""

from __future__ import annotations

from typing import Optional, Sequence

import torch
from PIL import Image, ImageDraw, ImageFont

from stgs_kernels.render import DEFAULT_PALETTE

from .classes import CLASS_NAMES, EMPTY, IGNORE

INK, PAPER, GREY = (20, 20, 20), (255, 255, 255), (120, 120, 120)


def font(size: int = 14):
    """Pillow's bundled scalable font at ``size`` pixels (its fixed bitmap font on Pillow without FreeType)."""
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):
        return ImageFont.load_default()


def to_image(image) -> Image.Image:
    """``[H, W, 3]`` (or ``[3, H, W]``) floats in [0, 1], or a ``PIL.Image``, as an RGB ``PIL.Image``."""
    if isinstance(image, Image.Image):
        return image.convert("RGB")
    if image.dim() == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
        image = image.permute(1, 2, 0)
    if image.dim() != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must be [H, W, 3] or [3, H, W], got {tuple(image.shape)}")
    data = (image.detach().float().clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
    return Image.fromarray(data, "RGB")


def save(path: str, image) -> None:
    """Write a ``PIL.Image`` or an ``[H, W, 3]`` float tensor as a PNG."""
    to_image(image).save(path, format="PNG")


def _text_size(draw, text: str, f) -> tuple:
    box = draw.textbbox((0, 0), text, font=f)
    return box[2] - box[0], box[3] - box[1]


def upscale(image, factor: int) -> Image.Image:
    """Nearest-neighbour enlargement (voxels and small camera images stay sharp)."""
    im = to_image(image)
    return im.resize((im.width * factor, im.height * factor), Image.NEAREST) if factor > 1 else im


def note(image, text: str) -> Image.Image:
    """``image`` with ``text`` in a white box across its middle (e.g. "nothing predicted")."""
    im = to_image(image).copy()
    draw = ImageDraw.Draw(im)
    f = font(max(12, im.width // 24))
    lines = text.split("\n")
    sizes = [_text_size(draw, t, f) for t in lines]
    w, h = max(s[0] for s in sizes) + 20, sum(s[1] + 6 for s in sizes) + 14
    x0, y0 = (im.width - w) // 2, (im.height - h) // 2
    draw.rectangle([x0, y0, x0 + w, y0 + h], fill=PAPER, outline=INK, width=2)
    y = y0 + 8
    for t, (tw, th) in zip(lines, sizes):
        draw.text(((im.width - tw) // 2, y), t, fill=INK, font=f)
        y += th + 6
    return im


def colour_key(classes: Sequence[int], width: int, palette=DEFAULT_PALETTE, names=CLASS_NAMES) -> Image.Image:
    """A strip of colour swatches with the class names, wrapped to ``width`` pixels."""
    f = font(14)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    items = [(c, names[c] if c < len(names) else str(c)) for c in classes]
    rows, row, x = [], [], 10
    for c, name in items:
        w = 18 + 6 + _text_size(probe, name, f)[0] + 18
        if row and x + w > width:
            rows.append(row)
            row, x = [], 10
        row.append((c, name, x))
        x += w
    if row:
        rows.append(row)
    im = Image.new("RGB", (width, 10 + 26 * max(1, len(rows))), PAPER)
    draw = ImageDraw.Draw(im)
    for r, entries in enumerate(rows):
        y = 8 + 26 * r
        for c, name, x in entries:
            rgb = tuple(int(round(255 * v)) for v in palette[c])
            draw.rectangle([x, y, x + 18, y + 18], fill=rgb, outline=INK)
            draw.text((x + 24, y + 1), name, fill=INK, font=f)
    return im


def classes_in(*labels: torch.Tensor, empty_class: int = EMPTY) -> list:
    """The classes that occur in any of ``labels``, but the empty one and the ignored ``others``."""
    present = set()
    for lab in labels:
        present.update(int(c) for c in torch.unique(lab.cpu()))
    return sorted(c for c in present if c not in (empty_class, IGNORE))


def figure(rows: Sequence[Sequence[tuple]], title: str = "", row_labels: Optional[Sequence[str]] = None,
           key: Optional[Sequence[int]] = None, caption: str = "", scale: int = 1) -> Image.Image:
    """Panels ``rows[r][c] = (title, image)`` (images ``[H, W, 3]`` or ``PIL.Image``, enlarged ``scale`` times) on a
    grid, each under its title; a ``title`` over all, ``row_labels`` on the left, a colour key of the classes in
    ``key`` and a ``caption`` line below."""
    panels = [[(t, upscale(im, scale)) for t, im in row] for row in rows]
    f_title, f_panel, f_small = font(20), font(15), font(13)
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    col_w = [max(row[c][1].width for row in panels if c < len(row)) for c in range(max(len(r) for r in panels))]
    row_h = [max(im.height for _, im in row) for row in panels]
    label_w = 0
    if row_labels:
        label_w = max(_text_size(probe, t, f_panel)[0] for t in row_labels) + 16
    gap, head = 8, 22
    width = label_w + sum(col_w) + gap * (len(col_w) + 1)
    top = 36 if title else 6
    height = top + sum(h + head + gap for h in row_h) + gap
    key_im = colour_key(key, width) if key else None
    cap_h = 22 if caption else 0
    im = Image.new("RGB", (width, height + (key_im.height if key_im else 0) + cap_h), PAPER)
    draw = ImageDraw.Draw(im)
    if title:
        draw.text((gap + 2, 8), title, fill=INK, font=f_title)
    y = top
    for r, row in enumerate(panels):
        x = label_w + gap
        if row_labels:
            th = _text_size(probe, row_labels[r], f_panel)[1]
            draw.text((gap, y + head + (row_h[r] - th) // 2), row_labels[r], fill=INK, font=f_panel)
        for c, (t, pim) in enumerate(row):
            draw.text((x, y + 2), t, fill=INK, font=f_panel)
            im.paste(pim, (x, y + head))
            draw.rectangle([x - 1, y + head - 1, x + pim.width, y + head + pim.height], outline=GREY)
            x += col_w[c] + gap
        y += row_h[r] + head + gap
    if key_im:
        im.paste(key_im, (0, height))
    if caption:
        draw.text((gap + 2, height + (key_im.height if key_im else 0) + 2), caption, fill=GREY, font=f_small)
    return im


def loss_plot(losses: Sequence[float], title: str = "training loss", width: int = 720, height: int = 400
              ) -> Image.Image:
    """The loss per step with axes, tick values, axis names and the step count in the title."""
    im = Image.new("RGB", (width, height), PAPER)
    draw = ImageDraw.Draw(im)
    f, f_small, f_title = font(14), font(12), font(18)
    n = len(losses)
    draw.text((12, 8), f"{title} ({n} steps)" if n else f"{title}: no steps recorded", fill=INK, font=f_title)
    left, right, top, bottom = 70, width - 20, 64, height - 50
    draw.rectangle([left, top, right, bottom], outline=INK)
    if n == 0:
        return im
    vals = [float(v) for v in losses]
    finite = [v for v in vals if v == v and abs(v) != float("inf")]
    lo, hi = (min(finite), max(finite)) if finite else (0.0, 1.0)
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    for i in range(5):  # y ticks
        v = lo + (hi - lo) * i / 4
        y = bottom - (bottom - top) * i / 4
        draw.line([left, y, right, y], fill=(225, 225, 225))
        label = f"{v:.3g}"
        draw.text((left - 8 - _text_size(draw, label, f_small)[0], y - 7), label, fill=INK, font=f_small)
    last = max(1, n - 1)
    for step in sorted({round(last * i / 4) for i in range(5)}):  # x ticks at whole steps
        x = left + (right - left) * step / last
        draw.line([x, bottom, x, bottom + 5], fill=INK)
        label = str(step + 1)
        draw.text((x - _text_size(draw, label, f_small)[0] / 2, bottom + 8), label, fill=INK, font=f_small)
    draw.text(((left + right) // 2 - 15, bottom + 28), "step", fill=INK, font=f)
    draw.text((left - 40, top - 24), "loss", fill=INK, font=f)
    points = [(left + (right - left) * i / last, bottom - (bottom - top) * (v - lo) / (hi - lo))
              for i, v in enumerate(vals) if v in finite or (v == v and abs(v) != float("inf"))]
    if len(points) > 1:
        draw.line(points, fill=(30, 80, 200), width=2)
    elif points:
        x, y = points[0]
        draw.ellipse([x - 3, y - 3, x + 3, y + 3], fill=(30, 80, 200))
    return im


def camera_mosaic(images: torch.Tensor, order: Sequence[int] = (1, 0, 5, 2, 3, 4)) -> torch.Tensor:
    """``[N, 3, H, W]`` surround images -> ``[2H, 3W, 3]``: front-left, front, front-right over back-left, back,
    back-right for the ring of :class:`stgs.data.SyntheticWorld` (camera n looks ``360 n / N`` degrees to the
    left of ahead); any N with a matching ``order``. :func:`camera_figure` adds the names."""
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


EMPTY_NOTE = "nothing predicted: every voxel is empty\n(an untrained model? train it longer)"


def _noted_if_empty(image, pred: torch.Tensor):
    """``image`` of the prediction ``pred``, with :data:`EMPTY_NOTE` on it where ``pred`` is empty everywhere."""
    return note(image, EMPTY_NOTE) if not bool((pred != EMPTY).any()) else image


def camera_figure(images: torch.Tensor, names: Sequence[str], order: Sequence[int] = (1, 0, 5, 2, 3, 4),
                  title: str = "the surround cameras", scale: int = 3) -> Image.Image:
    """``[N, 3, H, W]`` surround images as two titled rows (front-left, front, front-right over back-left, back,
    back-right for the synthetic ring), each under its camera's name, enlarged ``scale`` times."""
    tiles = [(names[n], images[n].permute(1, 2, 0)) for n in order]
    half = len(tiles) // 2
    return figure([tiles[:half], tiles[half:2 * half]], title=title, scale=scale)


def prediction_figure(pairs: Sequence[tuple], grid, row_labels: Sequence[str], title: str,
                      image_size=(240, 360)) -> Image.Image:
    """Ray-cast 3D views of ``(prediction, ground truth)`` label grids ``[X, Y, Z]``, a row each, under the
    titles "prediction" and "ground truth", with a colour key of the classes shown; an empty prediction says so
    on its panel."""
    rows = []
    for pred, gt in pairs:
        p_img = _noted_if_empty(occupancy_render(pred, grid, image_size), pred)
        rows.append([("prediction", p_img), ("ground truth", occupancy_render(gt, grid, image_size))])
    key = classes_in(*[t for pair in pairs for t in pair])
    return figure(rows, title=title, row_labels=row_labels, key=key,
                  caption="seen from behind and above the ego vehicle, which drives along +x (into the picture)")


def birds_eye_figure(pred: torch.Tensor, gt: torch.Tensor, title: str, scale: int = 4) -> Image.Image:
    """Bird's-eye views of a prediction and its ground truth (the highest occupied voxel per column, darker where
    lower), side by side under their titles, with a colour key; an empty prediction says so on its panel."""
    p_img = _noted_if_empty(upscale(birds_eye(pred), scale), pred)
    return figure([[("prediction", p_img), ("ground truth", upscale(birds_eye(gt), scale))]], title=title,
                  key=classes_in(pred, gt), caption="x (ahead) to the right, y (left) up, the ego at the centre; "
                                                    "darker = lower")


def single_prediction_figure(pred: torch.Tensor, grid, title: str, image_size=(240, 360)) -> Image.Image:
    """One prediction's 3D view under ``title`` with its colour key (``stgs predict --pictures``)."""
    img = _noted_if_empty(occupancy_render(pred, grid, image_size), pred)
    return figure([[("prediction", img)]], title=title, key=classes_in(pred))
