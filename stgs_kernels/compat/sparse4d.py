"""Sparse4D's / GaussianFormer's ``DeformableAggregationFunction``, computed by our sampling kernels.

Swap the import in an existing pipeline::

    # from .ops import DeformableAggregationFunction as DAF
    from stgs_kernels.compat.sparse4d import DeformableAggregationFunction as DAF

Layout (Sparse4D v2, as GaussianFormer ships it): ``mc_ms_feat [bs, N_cam, sum(H_l W_l), C]``,
``spatial_shape [L, 2]`` (H_l, W_l), ``scale_start_index [L]``, ``sampling_location [bs, num_pts, N_cam, 2]``
normalised to [0, 1] (u / W, v / H), ``weights [bs, num_pts, N_cam, L, G]`` -> ``[bs, num_pts, C]``.
A (point, camera) counts only where ``0 < u < 1`` and ``0 < v < 1``; bilinear sampling uses
align_corners=False and zeros outside a level. Unlike the CUDA extension this runs on CPU too, in float64
as well as float32, with any C divisible by G and any batch size; non-finite locations are ignored.
"""

from __future__ import annotations

import torch

from ..sampling import op as _op


def deformable_aggregation(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights):
    """Functional form of :class:`DeformableAggregationFunction` (same arguments)."""
    if isinstance(mc_ms_feat, torch.Tensor) and mc_ms_feat.dim() == 3:
        raise ValueError("mc_ms_feat of shape [bs, N_cam * sum(HW), C] is Sparse4D v3's layout; this adapter "
                         "implements the v2 / GaussianFormer layout [bs, N_cam, sum(HW), C]")
    return _op.sample_locations(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights)


class DeformableAggregationFunction:
    """Drop-in for Sparse4D's autograd Function: call ``DeformableAggregationFunction.apply(...)``.

    Gradients flow to ``mc_ms_feat``, ``sampling_location`` and ``weights`` through our custom ops.
    """

    @staticmethod
    def apply(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights):
        return deformable_aggregation(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights)

    @staticmethod
    def feature_maps_format(feature_maps, inverse=False):
        """``[B, N, C, H_l, W_l]`` per level -> ``[col_feats [B, N, sum HW, C], spatial_shape [L, 2],
        scale_start_index [L]]`` as Sparse4D's helper; ``inverse=True`` turns such a triple back into the
        per-level list.

        The two index tensors stay on the CPU (int64): passed back to ``apply`` they are checked against the
        features and turned into cached device tables, with no host-device copy per call."""
        if inverse:
            col_feats, spatial_shape, _ = feature_maps
            return _op.unflatten_levels(col_feats, spatial_shape)
        flat, shapes = _op.flatten_levels(list(feature_maps))
        table = torch.tensor(shapes, dtype=torch.int64)
        sizes = table[:, 0] * table[:, 1]
        return [flat, table, sizes.cumsum(0) - sizes]


__all__ = ["DeformableAggregationFunction", "deformable_aggregation"]
