"""Where the time of one splatting call goes: per-kernel GPU time (torch.profiler) against wall time.

    python benchmarks/profile_splat.py [--workload a] [--mode additive] [--out DIR]

Prints the profiler's table (sorted by device time) and three numbers per phase (forward, forward+backward):
wall ms per call with a sync after each call, wall ms per call when 50 calls are queued back to back
(host-bound if it equals the first), and the sum of GPU kernel time per call.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from splat import PC_RANGE, WORKLOADS, make_inputs  # noqa: E402

from stgs_kernels import GridSpec, splat_gaussians  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workload", default="a")
    p.add_argument("--mode", default="additive")
    p.add_argument("--chunk-size", type=int, default=None)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    device = torch.device("cuda")
    w = WORKLOADS[args.workload]
    ins = make_inputs(w["K"], w["scale"], device)
    grid = GridSpec.from_pc_range(PC_RANGE, 0.5)

    def call():
        out = splat_gaussians(*ins, grid, mode=args.mode, sigma=w["sigma"], chunk_size=args.chunk_size)
        return out if isinstance(out, torch.Tensor) else out[1]

    def fwd():
        with torch.no_grad():
            call()

    grad = None

    def fwd_bwd():
        nonlocal grad
        out = call()
        if grad is None:
            grad = torch.randn_like(out)
        torch.autograd.grad(out, ins, grad)

    from torch.profiler import ProfilerActivity, profile

    for name, fn in (("forward", fwd), ("forward+backward", fwd_bwd)):
        for _ in range(5):
            fn()
        torch.cuda.synchronize()
        n = 50
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
            torch.cuda.synchronize()
        synced = (time.perf_counter() - t0) / n * 1e3
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        host = (time.perf_counter() - t0) / n * 1e3
        torch.cuda.synchronize()
        queued = (time.perf_counter() - t0) / n * 1e3
        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            for _ in range(10):
                fn()
            torch.cuda.synchronize()
        events = prof.key_averages()
        gpu_us = sum(getattr(e, "self_device_time_total", 0) for e in events) / 10
        print(f"\n== {name} (workload {args.workload}, {args.mode}): wall synced {synced:.3f} ms, "
              f"host issue {host:.3f} ms, queued {queued:.3f} ms, GPU kernels {gpu_us / 1e3:.3f} ms per call")
        print(events.table(sort_by="self_device_time_total", row_limit=25, max_name_column_width=60))
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            prof.export_chrome_trace(os.path.join(args.out, f"trace_{args.workload}_{name.replace('+', '_')}.json"))


if __name__ == "__main__":
    main()
