"""Swap Sparse4D's / GaussianFormer's DeformableAggregationFunction for ours in an existing pipeline.

In GaussianFormer's ``model/encoder/gaussian_encoder/deformable_module.py`` (or Sparse4D v2's blocks) the
only change is the import:

    # from .ops import DeformableAggregationFunction as DAF
    from stgs_kernels.compat.sparse4d import DeformableAggregationFunction as DAF

``DAF.feature_maps_format`` and ``DAF.apply(mc_ms_feat, spatial_shape, scale_start_index,
sampling_location, weights)`` keep their signatures; this runs on CPU too, with any channel count.

    python examples/sparse4d_swap.py [--device cpu|cuda]
"""

import argparse

import torch

from stgs_kernels import quiet_warp
from stgs_kernels.compat.sparse4d import DeformableAggregationFunction as DAF


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="all of Warp's messages")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args(argv)
    quiet_warp(verbose=args.debug)  # Warp's banner and load lines only with --debug
    device = args.device
    torch.manual_seed(0)
    bs, N, C, G, num_pts = 2, 6, 128, 4, 1300
    feature_maps = [torch.randn(bs, N, C, h, w, device=device, requires_grad=True) for h, w in [(54, 100), (27, 50)]]
    col_feats, spatial_shape, scale_start_index = DAF.feature_maps_format(feature_maps)
    sampling_location = torch.rand(bs, num_pts, N, 2, device=device, requires_grad=True)  # normalised (u, v)
    weights = torch.rand(bs, num_pts, N, len(feature_maps), G, device=device, requires_grad=True)

    out = DAF.apply(col_feats, spatial_shape, scale_start_index, sampling_location, weights)  # [bs, num_pts, C]
    out.sum().backward()
    print(f"device {device}: output {tuple(out.shape)}, grad of the features {feature_maps[0].grad.abs().sum():.4g}, "
          f"of the locations {sampling_location.grad.abs().sum():.4g}")


if __name__ == "__main__":
    main()
