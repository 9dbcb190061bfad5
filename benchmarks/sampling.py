"""Benchmark multi-camera deformable sampling (projection included) against the grid_sample reference.

    python benchmarks/sampling.py                    # CPU, or CUDA when present
    python benchmarks/sampling.py --device cuda --json benchmarks/results/sampling_cuda.json

Workload (GaussianFormer's nuScenes config): B = 1, K = 25,600 Gaussians x 13 points, 6 cameras of
1600 x 864 (W x H), 4 levels of 128 channels (108x200, 54x100, 27x50, 14x25),
4 groups; the Gaussians fill the 100 m x 100 m x 8 m grid, so each point is seen by one or two cameras.
Rows: the op ("warp"), the op on a history frame of the model ("features without grad"), the op as the model
calls it, cameras checked once by the caller ("cameras not checked"), the op with its rows taken as they come
instead of in query_order's spatial order ("rows unordered"), the op with the feature gradient formed the way
the device does not default to ("feature grad scattered" on CUDA, "gathered" on the CPU: feature_grad=), on
CUDA the op replayed as a CUDA graph ("CUDA graph": GPU time without launch overhead), and the torch reference.
Prints median times (ms) and, on CUDA, peak extra memory (MB), and writes JSON.
"""

from __future__ import annotations

import argparse
import time

import torch

from stgs_kernels import project_points, sample_multiview
from stgs_kernels.sampling import reference
from stgs_kernels.testing import surround_lidar2img

from common import device_name, measure, measure_graphed, print_table, write_json

IMAGE = (864, 1600)
SHAPES = [(108, 200), (54, 100), (27, 50), (14, 25)]


def make_inputs(K, P, device, N=6, C=128, G=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-50.0, -50.0, -5.0])
    hi = torch.tensor([50.0, 50.0, 3.0])
    centres = torch.rand(1, K, 1, 3, generator=gen) * (hi - lo) + lo
    pts = centres + 0.5 * torch.randn(1, K, P, 3, generator=gen)
    cams = surround_lidar2img(1, N, IMAGE, fov_deg=70.0).float()
    levels = [torch.randn(1, N, C, h, w, generator=gen) for h, w in SHAPES]
    w = torch.rand(1, K, P, N, len(SHAPES), G, generator=gen)
    return ([t.to(device).requires_grad_() for t in levels], pts.to(device).requires_grad_(), cams.to(device),
            w.to(device).requires_grad_())


def bench_impl(fn, ins, device, repeats, warmup, feature_grad=True, graph=False):
    """``feature_grad=False``: the features carry no gradient (a history frame of the model, whose image
    features come from the backbone without gradient); only points and weights get one. ``graph``: time
    replays of CUDA graphs of the calls (``measure_graphed``)."""
    levels, pts, cams, w = ins
    if not feature_grad:
        levels = [t.detach() for t in levels]
    wrt = [pts, w, *levels] if feature_grad else [pts, w]
    grad = None

    def fwd():
        with torch.no_grad():
            return fn(levels, pts, cams, IMAGE, w)

    def fwd_bwd():
        nonlocal grad
        out = fn(levels, pts, cams, IMAGE, w)
        if grad is None:
            grad = torch.randn(out.shape, generator=torch.Generator().manual_seed(1)).to(device)
        return torch.autograd.grad(out, wrt, grad)

    if graph:
        fwd_bwd()  # the output gradient is made outside the capture
        return measure_graphed(fwd, fwd_bwd, device, repeats, warmup)
    return measure(fwd, fwd_bwd, device, repeats, warmup)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--queries", type=int, default=25_600)
    p.add_argument("--points", type=int, default=13)
    p.add_argument("--repeats", type=int, default=None, help="timed runs (default 30 on CUDA, 3 on CPU)")
    p.add_argument("--reference-repeats", type=int, default=3)
    p.add_argument("--no-reference", action="store_true")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    device = torch.device(args.device)
    repeats = args.repeats or (30 if device.type == "cuda" else 3)
    ins = make_inputs(args.queries, args.points, device)
    _, visible = project_points(ins[1].detach(), ins[2], IMAGE)
    seen = visible.sum(-1).float()
    name = device_name(device)
    results = {"device": name, "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "queries": args.queries, "points": args.points,
               "cameras_per_point": {k: float((seen == k).float().mean()) for k in range(4)}}
    results["warp"] = bench_impl(sample_multiview, ins, device, repeats, warmup=2)
    results["warp, features without grad"] = bench_impl(sample_multiview, ins, device, repeats, warmup=2,
                                                        feature_grad=False)
    # the op as the model calls it: cameras checked once per batch by the caller, so no sync per call (the
    # default check reads a flag back from the GPU, which keeps the host from queueing ahead)
    results["warp, cameras not checked"] = bench_impl(
        lambda *a: sample_multiview(*a, check_cameras=False), ins, device, repeats, warmup=2)
    # the same op with its rows taken as they come (the queries are in random order, as the model's Gaussians
    # are): what query_order's spatial order saves
    from stgs_kernels.sampling import override_sample_plan
    with override_sample_plan(order_min_rows=1 << 62):
        results["warp, rows unordered"] = bench_impl(sample_multiview, ins, device, repeats, warmup=2)
    # the feature gradient formed the other way than the device's default: scattered with float atomics
    # (default on the CPU) or gathered per pixel from counting-sorted taps (default on CUDA)
    other = "scatter" if device.type == "cuda" else "gather"
    results[f"warp, feature grad {other}ed"] = bench_impl(
        lambda *a: sample_multiview(*a, feature_grad=other), ins, device, repeats, warmup=2)
    # bfloat16 features (an autocast FPN's output), read as stored: half the bytes of every tap
    halves = ([[t.detach().to(torch.bfloat16).requires_grad_() for t in ins[0]], *ins[1:]])
    results["warp, bfloat16 features"] = bench_impl(sample_multiview, halves, device, repeats, warmup=2)
    if device.type == "cuda":  # the op as a model captured whole as a CUDA graph sees it: no launch overhead
        results["warp, CUDA graph"] = bench_impl(lambda *a: sample_multiview(*a, check_cameras=False), ins, device,
                                                 repeats, warmup=2, graph=True)
    if not args.no_reference:
        results["reference"] = bench_impl(reference.sample_multiview, ins, device, args.reference_repeats, warmup=1)

    print(f"\nsampling on {name}: K = {args.queries} x {args.points} points, median of {repeats} "
          f"(reference: {args.reference_repeats}); share of points seen by 0/1/2/3 cameras: "
          + " / ".join(f"{v:.2f}" for v in results["cameras_per_point"].values()))
    print_table([(impl, r) for impl, r in results.items() if isinstance(r, dict) and "forward_ms" in r], width=30)
    write_json(args.json, results)


if __name__ == "__main__":
    main()
