"""Benchmark the Gaussian submanifold convolution against the dense conv3d reference, in one run.

    python benchmarks/sparse_conv.py                 # CPU, or CUDA when present
    python benchmarks/sparse_conv.py --device cuda --json benchmarks/results/sparse_conv_cuda.json

Workload (GaussianFormer's nuScenes self-encoding): B = 1, K = 25,600 Gaussians uniform over the
200 x 200 x 16 grid of 0.5 m, 128 -> 128 channels, kernel 5. The rulebook (gaussian_neighbours) is built
once and timed apart; "fwd+bwd" is the convolution plus gradients of features and weight. On CUDA each path
is also timed as a replayed CUDA graph ("CUDA graph" rows): its GPU time without the host's launch overhead.
"""

from __future__ import annotations

import argparse
import time

import torch

from stgs_kernels import gaussian_neighbours, submanifold_conv3d
from stgs_kernels.sparse_conv import reference

from common import device_name, measure, measure_graphed, print_table, timed, write_json

PC = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]


def make_inputs(K, C, device, seed=0):
    """Means ``[1, K, 3]`` uniform over the grid, features ``[1, K, C]`` and kernel-5 weight ``[125, C, C]``
    (both requiring grad), and an output gradient ``[1, K, C]``."""
    gen = torch.Generator().manual_seed(seed)
    m = (torch.rand(1, K, 3, generator=gen) * torch.tensor([100.0, 100.0, 8.0]) - torch.tensor([50.0, 50.0, 5.0]))
    f = torch.randn(1, K, C, generator=gen).to(device).requires_grad_()
    w = (torch.randn(125, C, C, generator=gen) / (125 * C) ** 0.5).to(device).requires_grad_()
    go = torch.randn(1, K, C, generator=gen).to(device)
    return m.to(device), f, w, go


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--gaussians", type=int, default=25_600)
    p.add_argument("--channels", type=int, default=128)
    p.add_argument("--repeats", type=int, default=None, help="timed runs (default 30 on CUDA, 5 on CPU)")
    p.add_argument("--reference-repeats", type=int, default=3)
    p.add_argument("--no-reference", action="store_true")
    p.add_argument("--algorithms", default=None, help="comma list of gemm,implicit,per_offset (default: the device's)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    device = torch.device(args.device)
    repeats = args.repeats or (30 if device.type == "cuda" else 5)
    K, C = args.gaussians, args.channels
    m, f, w, go = make_inputs(K, C, device)
    build_ms, _ = timed(lambda: gaussian_neighbours(m, 0.5, PC, 5), device, repeats, warmup=2)
    nb = gaussian_neighbours(m, 0.5, PC, 5)
    name = device_name(device)
    results = {"device": name, "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"), "gaussians": K,
               "channels": C, "pairs": nb.num_pairs, "rulebook_ms": build_ms, "rows": []}
    algos = args.algorithms.split(",") if args.algorithms else [None]

    def bench(fn, reps, warmup, graph=False):
        def fwd():
            with torch.no_grad():
                fn()

        def fwd_bwd():
            torch.autograd.grad(fn(), [f, w], go)

        return (measure_graphed if graph else measure)(fwd, fwd_bwd, device, reps, warmup)

    for a in algos:
        for graph in [False, True] if device.type == "cuda" else [False]:
            row = bench(lambda: submanifold_conv3d(f, nb, w, algorithm=a), repeats, 2, graph)
            results["rows"].append({"impl": f"warp ({a or 'default'}){', CUDA graph' if graph else ''}", **row})
    if not args.no_reference:
        results["rows"].append({"impl": "dense reference",
                                **bench(lambda: reference.submanifold_conv3d(f, m, w, 0.5, PC), args.reference_repeats,
                                        1)})

    print(f"\nsubmanifold conv on {name}: K = {K}, {C} -> {C}, kernel 5, {nb.num_pairs} pairs; rulebook "
          f"{build_ms:.2f} ms; median of {repeats} (reference: {args.reference_repeats})")
    print_table([(r["impl"], r) for r in results["rows"]], width=30)
    write_json(args.json, results)


if __name__ == "__main__":
    main()
