"""Swap GaussianFormer's CUDA LocalAggregator for ours inside an existing pipeline.

In GaussianFormer's ``model/head/gaussian_head.py`` the only change is the import:

    # from model.head.localagg.local_aggregate import LocalAggregator
    from stgs_kernels.compat.gaussianformer import LocalAggregator
    # GaussianFormer-2 (model/head/localagg_prob):
    # from stgs_kernels.compat.gaussianformer import ProbLocalAggregator as LocalAggregator

The constructor and forward keep their signatures. This script builds the inputs the way GaussianFormer's
head does (voxel centres as query points, the inverse covariance as ``cov3D``) and runs both adapters
on CPU or CUDA, with a batch of two, which GaussianFormer's own op refuses.

    python examples/gaussianformer_swap.py [--device cpu|cuda] [--gaussians K]
"""

import argparse

import torch

from stgs_kernels import quiet_warp
from stgs_kernels.compat.gaussianformer import LocalAggregator, ProbLocalAggregator
from stgs_kernels.splat.reference import full_matrix, inverse_covariance


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="all of Warp's messages")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--gaussians", type=int, default=25_600)
    args = p.parse_args(argv)
    quiet_warp(verbose=args.debug)  # Warp's banner and load lines only with --debug
    device = args.device
    H, W, D = 200, 200, 16
    pc_min, grid_size = [-50.0, -50.0, -5.0], 0.5

    xs = [(torch.arange(n, device=device) + 0.5) * grid_size + o for n, o in zip((H, W, D), pc_min)]
    pts = torch.stack(torch.meshgrid(*xs, indexing="ij"), -1).reshape(1, -1, 3)  # [1, H*W*D, 3]

    B, K, C = 2, args.gaussians, 18
    means = torch.rand(B, K, 3, device=device) * torch.tensor([100.0, 100.0, 8.0], device=device) - torch.tensor(
        [50.0, 50.0, 5.0], device=device)
    scales = torch.rand(B, K, 3, device=device) * 0.56 + 0.08
    rots = torch.nn.functional.normalize(torch.randn(B, K, 4, device=device), dim=-1)
    opacities = torch.rand(B, K, 1, device=device)
    semantics = torch.randn(B, K, C, device=device, requires_grad=True)
    cov_inv = full_matrix(inverse_covariance(scales, rots))  # what GaussianFormer's head passes as cov3D

    agg = LocalAggregator(scale_multiplier=3, H=H, W=W, D=D, pc_min=pc_min, grid_size=grid_size).to(device)
    logits = agg(pts.expand(B, -1, -1), means, opacities, semantics, scales, cov_inv)  # [B, H*W*D, C]
    logits.sum().backward()
    print("LocalAggregator:", tuple(logits.shape), "grad ok:", semantics.grad.abs().sum().item() > 0)

    prob = ProbLocalAggregator(scale_multiplier=3, H=H, W=W, D=D, pc_min=pc_min, grid_size=grid_size, radii_min=1)
    sem, occ, density = prob.to(device)(pts[:1], means[:1], opacities[:1], semantics[:1], scales[:1], cov_inv[:1])
    print("ProbLocalAggregator:", tuple(sem.shape), tuple(occ.shape), tuple(density.shape))


if __name__ == "__main__":
    main()
