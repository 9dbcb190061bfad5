"""Benchmark Gaussian-to-voxel splatting against the pure-torch reference, in one run.

    python benchmarks/splat.py                      # CPU, or CUDA when present
    python benchmarks/splat.py --device cuda --json benchmarks/results/splat_cuda.json

Workloads (B = 1, 200 x 200 x 16 grid of 0.5 m, C = 18, additive, ellipsoid support):
  a: K = 25,600, scales U[0.08, 0.64] m, 3 sigma   (GaussianFormer's 25600 config)
  b: K = 144,000, scales U[0.08, 0.32] m, 3 sigma  (GaussianFormer's 144000 config)
  c: K = 25,600, scales U[0.08, 1.8] m, 4 sigma    (GaussianFormer-2's large Gaussians)
Prints a table of median times (ms) and, on CUDA, peak extra memory (MB, above the inputs), and writes JSON.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time

import torch

from stgs_kernels import GridSpec, splat_gaussians
from stgs_kernels.splat import reference

from common import device_name, measure, print_table, write_json

PC_RANGE = [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0]
WORKLOADS = {
    "a": dict(K=25_600, scale=(0.08, 0.64), sigma=3.0),
    "b": dict(K=144_000, scale=(0.08, 0.32), sigma=3.0),
    "c": dict(K=25_600, scale=(0.08, 1.8), sigma=4.0),
}


def make_inputs(K, scale, device, C=18, seed=0):
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor(PC_RANGE[:3])
    hi = torch.tensor(PC_RANGE[3:])
    m = torch.rand(1, K, 3, generator=gen) * (hi - lo) + lo
    s = torch.rand(1, K, 3, generator=gen) * (scale[1] - scale[0]) + scale[0]
    r = torch.nn.functional.normalize(torch.randn(1, K, 4, generator=gen), dim=-1)
    a = torch.rand(1, K, generator=gen)
    f = torch.randn(1, K, C, generator=gen)
    return [t.to(device).requires_grad_() for t in (m, s, r, a, f)]


def bench_impl(splat, ins, grid, sigma, device, repeats, warmup):
    grad = None

    def fwd():
        with torch.no_grad():
            return splat(*ins, grid, sigma=sigma)

    def fwd_bwd():
        nonlocal grad
        out = splat(*ins, grid, sigma=sigma)
        if grad is None:
            grad = torch.randn(out.shape, generator=torch.Generator().manual_seed(1)).to(device)
        torch.autograd.grad(out, ins, grad)

    return measure(fwd, fwd_bwd, device, repeats, warmup)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--workloads", default="abc")
    p.add_argument("--repeats", type=int, default=None, help="timed runs (default 30 on CUDA, 7 on CPU)")
    p.add_argument("--reference-repeats", type=int, default=3)
    p.add_argument("--reference-workloads", default=None,
                   help="workloads to also time the torch reference on (default: all on CUDA, 'a' on CPU)")
    p.add_argument("--chunk-size", type=int, default=None,
                   help="voxels per work item of the Warp op (default: the op's own choice per device)")
    p.add_argument("--algorithm", default="auto", help="the forward's algorithm (auto, scatter, gather)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    device = torch.device(args.device)
    repeats = args.repeats or (30 if device.type == "cuda" else 7)
    ref_workloads = args.reference_workloads
    if ref_workloads is None:
        ref_workloads = "abc" if device.type == "cuda" else "a"
    grid = GridSpec.from_pc_range(PC_RANGE, 0.5)
    name = device_name(device)
    results = {"device": name, "chunk_size": args.chunk_size, "algorithm": args.algorithm, "torch": torch.__version__,
               "date": time.strftime("%Y-%m-%d"), "rows": []}
    for key in args.workloads:
        w = WORKLOADS[key]
        ins = make_inputs(w["K"], w["scale"], device)
        row = {"workload": key, **{k: v for k, v in w.items()}}
        fast = functools.partial(splat_gaussians, chunk_size=args.chunk_size, algorithm=args.algorithm)
        row["warp"] = bench_impl(fast, ins, grid, w["sigma"], device, repeats, warmup=2)
        if key == "a":  # bfloat16 features: the output in bfloat16 too (sums in float32)
            halves = [*ins[:4], ins[4].detach().to(torch.bfloat16).requires_grad_()]
            row["warp, bfloat16 features"] = bench_impl(fast, halves, grid, w["sigma"], device, repeats, warmup=2)
        if key in ref_workloads:
            row["reference"] = bench_impl(reference.splat_gaussians, ins, grid, w["sigma"], device,
                                          args.reference_repeats, warmup=1)
        results["rows"].append(row)
        print(f"workload {key} done", file=sys.stderr, flush=True)

    print(f"\nsplatting on {name}, median of {repeats} (reference: {args.reference_repeats})")
    print_table([(f"{row['workload']}  {impl}", row[impl]) for row in results["rows"]
                 for impl in ("warp", "warp, bfloat16 features", "reference") if impl in row],
                label="workload  impl", width=32)
    write_json(args.json, results)


if __name__ == "__main__":
    main()
