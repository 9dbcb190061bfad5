"""Streaming prediction over whole scenes: what ``stgs predict`` runs.

Frames are read one at a time in scene order (a dataset built with ``num_frames = 1``) and fed to
:class:`stgs.streaming.StreamingSTGS`, which keeps the last tau - 1 frames' image features, so every frame
goes through the backbone once. Each prediction is written as ``OUT/<scene>/<frame>.npz`` holding
``labels`` (``uint8 [X, Y, Z]``, argmax over the 18 classes, 17 = empty) and, with ``save_logits``,
``logits`` (``float16 [18, X, Y, Z]``). When the dataset has labels, IoU / mIoU / STCV are accumulated too.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Optional

import numpy as np
import torch

from stgs_kernels import GridSpec

from .metrics import OccupancyMetrics, TemporalConsistency
from .model import STGS
from .streaming import StreamingSTGS
from .train import progress_bar
from .viz import save, single_prediction_figure


def single_frame_config(config):
    """The config a dataset needs to yield single frames (the history comes from the streaming cache)."""
    return dataclasses.replace(config, num_frames=1)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name)) or "scene"


@torch.no_grad()
def predict(model: STGS, frames, out_dir: str, device: str = "cpu", save_logits: bool = False,
            pictures: bool = False, progress: bool = True, limit: Optional[int] = None) -> dict:
    """Run ``model`` over ``frames`` (a dataset of single-frame items in scene order: ``images [1, N, 3, H, W]``,
    ``lidar2img [1, N, 4, 4]``, ``lidar2global [1, 4, 4]``, ``scene``, ``frame``, optional ``labels``) and
    write one ``.npz`` per frame (and with ``pictures`` a ray-cast ``.png`` of the prediction) under
    ``out_dir``. Returns ``{"frames": n, "files": [...], "metrics": {...} or None}``."""
    model = model.to(device).eval()
    stream = StreamingSTGS(model)
    grid = GridSpec.from_pc_range(list(model.config.pc_range), model.config.voxel_size)
    occ, tc, files, labelled = OccupancyMetrics(), TemporalConsistency(grid), [], False
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 0):
        raise ValueError(f"limit must be an integer >= 0 or None, got {limit!r}")
    n = len(frames) if limit is None else min(limit, len(frames))
    with progress_bar(n, "predicting", progress, unit="frame") as bar:
        for i in range(n):
            item = frames[i]
            if item["images"].shape[0] != 1:
                raise ValueError("predict() reads single frames: build the dataset with single_frame_config(config)")
            frame = {"images": item["images"][None].to(device), "lidar2img": item["lidar2img"][None].to(device),
                     "lidar2global": item["lidar2global"][None].to(device), "scene": [item["scene"]]}
            logits = stream.step(frame)[0]
            pred = logits.argmax(0).to(torch.uint8).cpu()
            folder = os.path.join(out_dir, _safe(item["scene"]))
            os.makedirs(folder, exist_ok=True)
            path = os.path.join(folder, f"{int(item.get('frame', i)):04d}.npz")
            arrays = {"labels": pred.numpy()}
            if save_logits:
                arrays["logits"] = logits.to(torch.float16).cpu().numpy()
            tmp = path + ".tmp.npz"
            np.savez_compressed(tmp, **arrays)
            os.replace(tmp, path)  # a reader never sees half a file
            files.append(path)
            if pictures:
                save(path[:-4] + ".png", single_prediction_figure(
                    pred.long(), grid, title=f"{item['scene']}, frame {int(item.get('frame', i))}"))
            if "labels" in item:
                labelled = True
                occ.update(pred.long()[None], item["labels"][None])
                tc.update(pred.long(), item["lidar2global"][-1], item["scene"])
            bar.update(1)
    metrics = {**occ.compute(), **tc.compute()} if labelled else None
    return {"frames": n, "files": files, "metrics": metrics}
