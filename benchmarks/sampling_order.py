"""Does the order of the queries matter? The sampling benchmark's workload with its queries in random order
(as the model's Gaussians are) and sorted along a space-filling order of their position, so that the rows a
block and its neighbours handle read neighbouring pixels (L1 and L2 hits).

    python benchmarks/sampling_order.py [--device cuda] [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import measure  # noqa: E402
from sampling import IMAGE, make_inputs  # noqa: E402

from stgs_kernels import sample_multiview  # noqa: E402


def morton_order(xy: torch.Tensor, cell: float) -> torch.Tensor:
    """Permutation sorting points [K, 2] along a Z-order curve of ``cell``-sized cells."""
    q = ((xy - xy.min(0).values) / cell).long().clamp(0, 2 ** 15 - 1)
    key = torch.zeros(len(xy), dtype=torch.long, device=xy.device)
    for bit in range(15):
        key |= ((q[:, 0] >> bit) & 1) << (2 * bit) | ((q[:, 1] >> bit) & 1) << (2 * bit + 1)
    return key.argsort()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args()
    args.device = torch.device(args.device)
    levels, pts, cams, w = make_inputs(25_600, 13, args.device)
    order = morton_order(pts.detach()[0].mean(1)[:, :2], 1.0)
    cases = {"random order": (pts, w),
             "Z-order of 1 m cells": (pts.detach()[:, order].requires_grad_(), w.detach()[:, order].requires_grad_())}
    print(f"sampling, K = 25600 x 13 points, on {args.device}, median of {args.repeats}")
    for name, (p_, w_) in cases.items():
        def fwd():
            with torch.no_grad():
                return sample_multiview(levels, p_, cams, IMAGE, w_)

        g = torch.randn(25_600 * 128, generator=torch.Generator().manual_seed(1)).reshape(1, 25_600, 128)
        g = g.to(args.device)

        def fwd_bwd():
            out = sample_multiview(levels, p_, cams, IMAGE, w_)
            torch.autograd.grad(out, [p_, w_, *levels], g)

        r = measure(fwd, fwd_bwd, args.device, args.repeats, 3)
        print(f"{name:24s} fwd {r['forward_ms']:.2f} ms  fwd+bwd {r['forward_backward_ms']:.2f} ms")


if __name__ == "__main__":
    main()
