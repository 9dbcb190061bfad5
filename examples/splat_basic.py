"""Splat a few Gaussians into a voxel grid and look at the result.

    python examples/splat_basic.py [--device cpu|cuda] [--out splat_basic.png]

Works on CPU; uses CUDA when present.
"""

import argparse

import torch

from stgs_kernels import GridSpec, quiet_warp, splat_gaussians


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="all of Warp's messages")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", default="splat_basic.png", help="the picture (needs matplotlib)")
    args = p.parse_args(argv)
    quiet_warp(verbose=args.debug)  # Warp's banner and load lines only with --debug
    device = args.device
    grid = GridSpec.from_pc_range([-10, -10, -2, 10, 10, 2], voxel_size=0.25)  # 80 x 80 x 16

    # three Gaussians: a round blob, a long rotated one (45 degrees about z) and a flat disc
    means = torch.tensor([[[-4.0, 3.0, 0.0], [2.0, -1.0, 0.0], [5.0, 5.0, -1.0]]], device=device)
    scales = torch.tensor([[[1.0, 1.0, 1.0], [3.0, 0.5, 0.5], [1.5, 1.5, 0.2]]], device=device)
    half = torch.tensor(torch.pi / 8)
    rotations = torch.tensor([[[1.0, 0, 0, 0], [torch.cos(half), 0, 0, torch.sin(half)], [1.0, 0, 0, 0]]],
                             device=device)
    opacities = torch.tensor([[0.9, 0.7, 1.0]], device=device)
    features = torch.eye(3, device=device)[None]  # one channel per Gaussian, like one-hot semantics

    occ = splat_gaussians(means, scales, rotations, opacities, features, grid)  # [1, 3, 80, 80, 16]
    print("output", tuple(occ.shape), "max per channel", occ.amax(dim=(0, 2, 3, 4)).tolist())

    # probabilistic mode (GaussianFormer-2): occupancy in [0, 1] and normalised semantics
    occupancy, semantics = splat_gaussians(means, scales, rotations, opacities, features, grid, mode="probabilistic")
    print("occupied voxels (p > 0.5):", int((occupancy > 0.5).sum()))

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
        rgb = occ[0].amax(dim=-1).permute(2, 1, 0).clamp(0, 1).cpu()  # max over z, as an image (y up)
        axes[0].imshow(rgb.numpy(), origin="lower", extent=[-10, 10, -10, 10])
        axes[0].set_title("additive: max over z, one colour per Gaussian")
        axes[1].imshow(occupancy[0].amax(dim=-1).T.cpu().numpy(), origin="lower", extent=[-10, 10, -10, 10],
                       vmin=0, vmax=1)
        axes[1].set_title("probabilistic occupancy: max over z")
        fig.savefig(args.out, dpi=80, bbox_inches="tight")
        print(f"wrote {args.out}")
    except ImportError:
        print("(install matplotlib to get a picture)")


if __name__ == "__main__":
    main()
