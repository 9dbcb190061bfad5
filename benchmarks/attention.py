"""GISA's deformable cross-attention (``stgs.model.GaussianCrossAttention``) alone: the sampling weights from the
queries and camera embeddings, their masked softmax, the fused sampling and the output projection.

    python benchmarks/attention.py [--preset nuscenes|synthetic] [--device cpu|cuda] [--repeats N] [--json FILE]

Random queries, reference points spread over the preset's range and random feature maps of the preset's FPN
shapes (its image size over strides 8, 16, 32, 64), the preset's K, D, M, N, L, G; medians of forward (no grad)
and forward+backward (gradients of the queries, points, features and every parameter).
"""

from __future__ import annotations

import argparse
import time

import torch

from stgs.config import STGSConfig
from stgs.model.attention import GaussianCrossAttention
from stgs_kernels.testing import surround_lidar2img

from common import device_name, measure, print_table, repeats_of, run_arguments, write_json


def inputs(cfg: STGSConfig, device, small: bool = False, seed: int = 0):
    """(module, queries [1, K, D], points [1, K, M, 3], feature levels [1, N, D, H_l, W_l], lidar2img, image size)."""
    gen = torch.Generator().manual_seed(seed)
    K = max(cfg.num_gaussians // 100, 16) if small else cfg.num_gaussians
    D, M, N, L, G = cfg.embed_dims, cfg.num_points, cfg.num_cams, cfg.num_levels, cfg.num_groups
    H, W = cfg.image_size
    shapes = [(-(-H // s), -(-W // s)) for s in (8, 16, 32, 64)[:L]]
    attn = GaussianCrossAttention(D, num_groups=G, num_levels=L, num_points=M)
    with torch.no_grad():  # the module starts with zero weights (uniform attention); random ones, as trained
        attn.weights_fc.weight.copy_(torch.randn(attn.weights_fc.weight.shape, generator=gen) * 0.1)
    lo, hi = torch.tensor(cfg.pc_range[:3]), torch.tensor(cfg.pc_range[3:])
    pts = torch.rand(1, K, M, 3, generator=gen) * (hi - lo) + lo
    q = torch.randn(1, K, D, generator=gen)
    feats = [torch.randn(1, N, D, h, w, generator=gen) for h, w in shapes]
    cams = surround_lidar2img(1, N, (H, W)).float()
    return (attn.to(device), q.to(device), pts.to(device), [f.to(device) for f in feats], cams.to(device), (H, W))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="nuscenes")
    run_arguments(p, cpu_repeats=3, small="a hundredth of the Gaussians (a smoke run)")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    repeats = repeats_of(args, device)
    cfg = STGSConfig.preset(args.preset)
    attn, q, pts, feats, cams, image = inputs(cfg, device, args.small)
    leaves = [q.requires_grad_(), pts.requires_grad_(), *[f.requires_grad_() for f in feats]]

    def fwd():
        with torch.no_grad():
            return attn(q, pts, feats, cams, image)

    def fwd_bwd():
        attn.zero_grad(set_to_none=True)
        for t in leaves:
            t.grad = None
        attn(q, pts, feats, cams, image).square().sum().backward()

    row = measure(fwd, fwd_bwd, device, repeats, warmup=1 if device.type == "cpu" else 3)
    results = {"device": device_name(device), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "preset": args.preset, "small": args.small, "repeats": repeats, "queries": q.shape[1],
               "points": cfg.num_points, "cameras": cfg.num_cams, "levels": cfg.num_levels,
               "groups": cfg.num_groups, "channels": cfg.embed_dims, "attention": row}
    print(f"GISA cross-attention ({args.preset}: K = {q.shape[1]}, D = {cfg.embed_dims}, M = {cfg.num_points}, "
          f"N = {cfg.num_cams}, L = {cfg.num_levels}, G = {cfg.num_groups}) on {results['device']}, "
          f"median of {repeats}")
    print_table([("attention", row)])
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
