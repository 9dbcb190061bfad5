"""Occupancy metrics: IoU / mIoU (SurroundOcc protocol) and temporal consistency (STCV, paper eq. 20).

Both accumulate over a whole split (``update`` per frame, ``compute`` once); tensors may live on any device.
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from stgs_kernels import GridSpec

from .classes import CLASS_NAMES, EMPTY, IGNORE, NUM_CLASSES, SEMANTIC


def _labels(pred: torch.Tensor, spatial_dims: int = 3) -> torch.Tensor:
    """Class ids from ids ``[..., X, Y, Z]`` or logits ``[..., C, X, Y, Z]`` (argmax over C)."""
    if pred.is_floating_point():
        if pred.dim() < spatial_dims + 1:
            raise ValueError(f"logits must have shape [..., C, X, Y, Z], got {tuple(pred.shape)}")
        return pred.argmax(dim=-spatial_dims - 1)
    return pred.long()


class OccupancyMetrics:
    """IoU and mIoU accumulated over a split, as SurroundOcc / GaussianFormer report them.

    ``update(pred, label)``: pred is class ids ``[B, X, Y, Z]`` (or logits ``[B, C, X, Y, Z]``), label
    ``[B, X, Y, Z]`` ints. Voxels labelled ``ignore_class`` (0, "others") or outside ``[0, num_classes)``
    (e.g. 255) are left out of everything.

    ``compute()`` returns fractions in [0, 1]: ``iou`` = geometry IoU of "not empty" (pred != empty vs
    label != empty), ``miou`` = mean over classes 1..16 of TP / (TP + FP + FN) over the whole split,
    ``per_class`` = {name: IoU}. A class never labelled nor predicted has IoU NaN and is left out of the mean.
    """

    def __init__(self, num_classes: int = NUM_CLASSES, empty_class: int = EMPTY, ignore_class: int = IGNORE,
                 classes=SEMANTIC, names=CLASS_NAMES):
        self.num_classes, self.empty_class, self.ignore_class = num_classes, empty_class, ignore_class
        self.classes, self.names = tuple(classes), tuple(names)
        self.reset()

    def reset(self) -> None:
        self.confusion = torch.zeros(self.num_classes, self.num_classes, dtype=torch.int64)  # [label, pred]

    def update(self, pred: torch.Tensor, label: torch.Tensor) -> None:
        p = _labels(pred)
        if p.shape != label.shape:
            raise ValueError(f"pred {tuple(p.shape)} and label {tuple(label.shape)} must have the same grid shape")
        lab = label.long()
        keep = (lab != self.ignore_class) & (lab >= 0) & (lab < self.num_classes)
        keep &= (p >= 0) & (p < self.num_classes)
        idx = lab[keep] * self.num_classes + p[keep]
        self.confusion += torch.bincount(idx, minlength=self.num_classes ** 2).reshape(
            self.num_classes, self.num_classes).cpu()

    def compute(self) -> dict:
        cm = self.confusion.double()
        e = self.empty_class
        occupied_label = torch.ones(self.num_classes, dtype=torch.bool)
        occupied_label[e] = False
        tp_geo = cm[occupied_label][:, occupied_label].sum()
        fp_geo = cm[e, occupied_label].sum()  # labelled empty, predicted occupied
        fn_geo = cm[occupied_label, e].sum()
        iou = (tp_geo / (tp_geo + fp_geo + fn_geo)).item() if (tp_geo + fp_geo + fn_geo) > 0 else math.nan
        per_class = {}
        for c in self.classes:
            tp = cm[c, c]
            fp = cm[:, c].sum() - tp
            fn = cm[c, :].sum() - tp
            denom = tp + fp + fn
            per_class[self.names[c]] = (tp / denom).item() if denom > 0 else math.nan
        valid = [v for v in per_class.values() if not math.isnan(v)]
        miou = sum(valid) / len(valid) if valid else math.nan
        return {"iou": iou, "miou": miou, "per_class": per_class}


class TemporalConsistency:
    """Spatial-Temporal Classification Variability (STCV, paper eq. 20; lower is better).

    ``update(pred [X, Y, Z], lidar2global [4, 4], scene)`` per frame, in time order within each scene.
    For consecutive frames t, t+1 of a scene, prediction t is aligned into frame t+1 by the ego motion: each
    voxel centre of frame t+1 is mapped through ``inv(lidar2global_t) @ lidar2global_t+1`` and reads the
    frame-t voxel that contains it. The voxels that count are those non-empty in frame t+1 and whose
    aligned frame-t voxel lies inside the grid and is non-empty (V_t and V_t+1; class 0 counts as non-empty).
    The pair's value is the share of those whose class changed; a scene's STCV is the mean over its pairs
    (pairs with no counted voxel are skipped), and ``compute()`` returns fractions: ``mstcv`` (mean over
    scenes), ``minstcv``, ``maxstcv`` and ``per_scene``. A frame whose scene differs from the previous
    update's starts a new sequence.
    """

    def __init__(self, grid: GridSpec, empty_class: int = EMPTY):
        if not isinstance(grid, GridSpec):
            raise TypeError(f"grid must be a GridSpec, got {type(grid).__name__}")
        self.grid, self.empty_class = grid, empty_class
        self.reset()

    def reset(self) -> None:
        self._prev: Optional[tuple] = None  # (scene, labels, pose)
        self._values: dict = {}

    def update(self, pred: torch.Tensor, lidar2global: torch.Tensor, scene: str) -> None:
        labels = _labels(pred)
        if tuple(labels.shape) != tuple(self.grid.shape):
            raise ValueError(f"pred must cover the grid {tuple(self.grid.shape)}, got {tuple(labels.shape)}")
        pose = torch.as_tensor(lidar2global, dtype=torch.float64, device=labels.device)
        if tuple(pose.shape) != (4, 4) or not torch.isfinite(pose).all():
            raise ValueError(f"lidar2global must be a finite [4, 4] matrix, got shape {tuple(pose.shape)}")
        if self._prev is not None and self._prev[0] == scene:
            value = self._pair(self._prev[1], self._prev[2], labels, pose)
            if value is not None:
                self._values.setdefault(scene, []).append(value)
        else:
            self._values.setdefault(scene, [])
        self._prev = (scene, labels, pose)

    def _pair(self, prev: torch.Tensor, prev_pose: torch.Tensor, cur: torch.Tensor, cur_pose: torch.Tensor):
        g = self.grid
        centres = g.centers(device=cur.device, dtype=torch.float64).reshape(-1, 3)
        to_prev = torch.linalg.solve(prev_pose, cur_pose)  # cur frame -> prev frame
        x = centres @ to_prev[:3, :3].T + to_prev[:3, 3]
        origin = torch.tensor(g.origin, dtype=torch.float64, device=cur.device)
        idx = torch.floor((x - origin) / g.voxel_size).long()
        shape = torch.tensor(g.shape, device=cur.device)
        inside = ((idx >= 0) & (idx < shape)).all(-1)
        idx = idx.clamp(min=torch.zeros_like(shape), max=shape - 1)
        aligned = prev[idx[:, 0], idx[:, 1], idx[:, 2]]
        c = cur.reshape(-1)
        both = inside & (aligned != self.empty_class) & (c != self.empty_class)
        n = int(both.sum())
        if n == 0:
            return None
        return float((aligned[both] != c[both]).sum()) / n

    def compute(self) -> dict:
        per_scene = {s: sum(v) / len(v) for s, v in self._values.items() if v}
        vals = list(per_scene.values())
        if not vals:
            return {"mstcv": math.nan, "minstcv": math.nan, "maxstcv": math.nan, "per_scene": {}}
        return {"mstcv": sum(vals) / len(vals), "minstcv": min(vals), "maxstcv": max(vals), "per_scene": per_scene}
