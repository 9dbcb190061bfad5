"""Occupancy losses: class-weighted cross-entropy and the Lovasz-softmax loss (Berman et al., CVPR 2018),
as GaussianFormer combines them (CE x10 + Lovasz x1, voxels labelled 0 left out, empty voxels left out of
the Lovasz term), applied to every block's output by the model.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .classes import EMPTY, IGNORE, NUM_CLASSES

# GaussianFormer's nuScenes class weights (configs, `manual_class_weight`), classes 0..17 in CLASS_NAMES order
GAUSSIANFORMER_CLASS_WEIGHTS = (
    1.01552756, 1.06897009, 1.30013094, 1.07253735, 0.94637502, 1.10087012, 1.26960524, 1.06258364, 1.189019,
    1.06217292, 1.00595144, 0.85706115, 1.03923299, 0.90867526, 0.8936431, 0.85486129, 0.8527829, 0.5,
)


def balanced_class_weights(counts) -> tuple:
    """Class weights ``1 / ln(1.02 + f_c)`` from per-class voxel counts (ENet's rule, Paszke et al. 2016):
    between 1.4 for a class that fills every voxel and 50.5 for one that never occurs, so rare classes count
    for more without one absent class dominating. ``counts``: ``[C]``, any non-negative numbers."""
    c = torch.as_tensor(counts, dtype=torch.float64)
    if c.dim() != 1 or c.numel() == 0 or not bool(torch.isfinite(c).all()) or bool((c < 0).any()):
        raise ValueError(f"counts must be a non-empty list of finite non-negative numbers, got {counts!r}")
    f = c / c.sum().clamp_min(1.0)
    return tuple((1.0 / torch.log(1.02 + f)).tolist())


def lovasz_grad(gt_sorted: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss at errors sorted in decreasing order:
    entry i is ``J_i - J_{i-1}``, where J_i is the Jaccard loss of predicting exactly the first i sorted
    elements as the class (Berman et al., eq. 8). ``gt_sorted`` holds 0/1 ground truth along ``dim`` (e.g.
    ``[N]``, or ``[C, N]`` with ``dim=1``: one row per class, each sorted by its own errors)."""
    total = gt_sorted.sum(dim, keepdim=True)
    seen = gt_sorted.cumsum(dim)  # ground truth among the first i
    n = gt_sorted.shape[dim]
    shape = [1] * gt_sorted.dim()
    shape[dim] = n
    first = torch.arange(1, n + 1, dtype=gt_sorted.dtype, device=gt_sorted.device).reshape(shape)
    # intersection total - seen, union total + (first - seen): the cumulative sum of 1 - gt without its own pass
    jaccard = 1.0 - (total - seen) / (total + first - seen)
    if n > 1:
        jaccard = torch.cat([jaccard.narrow(dim, 0, 1), jaccard.narrow(dim, 1, n - 1) - jaccard.narrow(dim, 0, n - 1)],
                            dim)
    return jaccard


_SAME_SIZE_INT = {2: torch.int16, 4: torch.int32, 8: torch.int64}
# the length from which torch's CPU sort of a 1D integer tensor takes its radix path (at::internal::GRAIN_SIZE);
# below it, it compares
RADIX_SORT_MIN = 32768


def _order_keys(errors: torch.Tensor) -> torch.Tensor:
    """Integers that sort as ``errors`` do: the bits of non-negative floats (NaN included, above every number,
    as torch.sort places it) read as signed integers of their size, which keep their order; an integer sort
    skips the float sort's NaN-aware comparisons."""
    return errors.detach().view(_SAME_SIZE_INT[errors.element_size()])


def _descending_order(errors: torch.Tensor) -> torch.Tensor:
    """``errors [C, N]`` (non-negative) -> int64 ``[C, N]``: each row's indices by decreasing error, NaN first
    (as ``torch.sort(descending=True)`` places it); ties in any order, which the Lovasz sum does not see.

    On the GPU one sort of all rows. On the CPU torch sorts a 2D tensor by comparisons, but a 1D tensor of
    non-negative integers of at least :data:`RADIX_SORT_MIN` entries by radix (fbgemm's, where torch has it),
    so there each row is sorted on its own, its keys flipped (largest integer minus the key: non-negative,
    ascending) for the ascending radix sort; shorter rows (a scene's few labelled voxels) go to numpy's
    ``argsort``, which sorts them faster than torch's comparisons."""
    keys = _order_keys(errors)
    if keys.device.type != "cpu":
        return torch.sort(keys, dim=1, descending=True).indices
    flipped = torch.iinfo(keys.dtype).max - keys
    if keys.shape[1] < RADIX_SORT_MIN:
        return torch.from_numpy(np.argsort(flipped.numpy(), axis=1).astype(np.int64, copy=False))
    order = torch.empty(keys.shape, dtype=torch.int64)
    for row, out in zip(flipped, order):
        torch.sort(row, stable=True, out=(torch.empty_like(row), out))
    return order


def lovasz_softmax(probs: torch.Tensor, labels: torch.Tensor, classes: str = "present") -> torch.Tensor:
    """Mean over classes of the Lovasz extension of ``1 - IoU_c`` at the errors ``|1[label = c] - p_c|``.

    probs ``[N, C]`` (softmax outputs), labels ``[N]`` in ``[0, C)``. ``classes="present"`` averages over the
    classes that occur in ``labels`` (Berman et al.'s default), ``"all"`` over every class. Returns 0 for
    N = 0. All classes are sorted in one call and nothing waits for the GPU (no per-class test); for the same
    reason labels outside ``[0, C)`` raise ``ValueError`` on the CPU only (on the GPU they belong to no class).
    """
    if classes not in ("present", "all"):
        raise ValueError(f"classes must be 'present' or 'all', got {classes!r}")
    if probs.numel() == 0:
        return probs.sum() * 0.0
    C = probs.shape[1]
    labels = labels.long()  # class indices: a float label is cut to its integer part
    if labels.device.type == "cpu":
        lo, hi = torch.aminmax(labels)
        if lo < 0 or hi >= C:
            raise ValueError(f"labels must lie in [0, {C}), got values from {int(lo)} to {int(hi)}")
    # one row per class, contiguous, so that each row is sorted in place of memory (compared in that layout
    # rather than one-hot rows transposed)
    fg = (labels[None, :] == torch.arange(C, device=labels.device)[:, None]).to(probs.dtype)  # [C, N]
    errors = (fg - probs.t()).abs()
    perm = _descending_order(errors)
    per_class = (errors.gather(1, perm) * lovasz_grad(fg.gather(1, perm), dim=1)).sum(1)  # [C]
    if classes == "all":
        return per_class.mean()
    present = (fg.sum(1) > 0).to(probs.dtype)
    return (per_class * present).sum() / present.sum().clamp_min(1.0)


def class_weight_tensor(class_weights: Optional[Sequence[float]], num_classes: int, device=None,
                        dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The ``[num_classes]`` weights :func:`occupancy_loss` takes as its ``class_weights``: these, or by
    default GaussianFormer's (for the 18 nuScenes classes; otherwise all 1). Made once and passed on, they spare
    each call a copy of host numbers to the device (on CUDA such a copy waits for the GPU)."""
    if class_weights is None:
        class_weights = GAUSSIANFORMER_CLASS_WEIGHTS if num_classes == NUM_CLASSES else [1.0] * num_classes
    return torch.as_tensor(class_weights, dtype=dtype, device=device)


def occupancy_loss(logits: torch.Tensor, labels: torch.Tensor, class_weights: Optional[Sequence[float]] = None,
                   ce_weight: float = 10.0, lovasz_weight: float = 1.0, ignore_label: int = IGNORE,
                   lovasz_ignore: int = EMPTY) -> dict:
    """logits ``[B, C, X, Y, Z]``, labels ``[B, X, Y, Z]`` -> ``{"ce", "lovasz", "total"}``.

    Voxels labelled ``ignore_label`` (0) count nowhere; the Lovasz term also leaves out voxels labelled
    ``lovasz_ignore`` (17, empty), as GaussianFormer. ``class_weights`` (C numbers, or a tensor such as
    :func:`class_weight_tensor` makes) default to GaussianFormer's. On a GPU the count of the Lovasz term's voxels
    is read back (one wait for the GPU); :func:`occupancy_losses` reads it once for several logits.
    """
    return occupancy_losses([logits], labels, class_weights, ce_weight, lovasz_weight, ignore_label, lovasz_ignore)[0]


def occupancy_losses(logits: Sequence[torch.Tensor], labels: torch.Tensor,
                     class_weights: Optional[Sequence[float]] = None, ce_weight: float = 10.0,
                     lovasz_weight: float = 1.0, ignore_label: int = IGNORE, lovasz_ignore: int = EMPTY) -> list:
    """:func:`occupancy_loss` of each of several logits of one batch (a model's blocks), ``[B, C, X, Y, Z]`` each,
    against the same labels: the voxels the Lovasz term reads are found once for all of them (on a GPU one
    read-back of their count instead of one per logits). -> a list of ``{"ce", "lovasz", "total"}``."""
    if len(logits) == 0:
        return []
    C = logits[0].shape[1]
    for lg in logits:
        if labels.shape != lg.shape[:1] + lg.shape[2:] or lg.shape[1] != C:
            raise ValueError(f"labels {tuple(labels.shape)} do not match logits {tuple(lg.shape)} without C")
    lab = labels.reshape(-1).long()
    keep = lab != ignore_label
    lovasz_voxels = torch.nonzero(keep & (lab != lovasz_ignore)).squeeze(1)  # the one read-back
    lovasz_labels = lab.index_select(0, lovasz_voxels)
    weights = {}  # (device, dtype) -> the class weights and the kept voxels' total weight, made once for each
    out = []
    for lg in logits:
        key = (lg.device, lg.dtype)
        if key not in weights:
            if isinstance(class_weights, torch.Tensor):
                w = class_weights.to(device=lg.device, dtype=lg.dtype)
            else:
                w = class_weight_tensor(class_weights, C, lg.device, lg.dtype)
            if w.numel() != C:
                raise ValueError(f"class_weights has {w.numel()} entries for {C} classes")
            weights[key] = w, (w[lab.clamp(0, C - 1)] * keep).sum().clamp_min(torch.finfo(w.dtype).tiny)
        w, kept_weight = weights[key]
        flat = lg.movedim(1, -1).reshape(-1, C)
        # the weighted mean over the kept voxels, 0 when none is kept (no test that would wait for the GPU)
        ce = F.cross_entropy(flat, lab, weight=w, ignore_index=ignore_label, reduction="sum") / kept_weight
        lovasz = lovasz_softmax(flat.index_select(0, lovasz_voxels).softmax(-1), lovasz_labels)
        out.append({"ce": ce, "lovasz": lovasz, "total": ce_weight * ce + lovasz_weight * lovasz})
    return out
