"""Where the time of one op call goes: GPU kernel time (torch.profiler) against host and wall time.

    python benchmarks/profile_ops.py splat [--workload a] [--mode additive] [--support ellipsoid]
    python benchmarks/profile_ops.py compat [--row splat_a]  # the GaussianFormer drop-in, as peers.py runs it
    python benchmarks/profile_ops.py sampling
    python benchmarks/profile_ops.py sparse_conv      # the convolution, rulebook built once
    python benchmarks/profile_ops.py rulebook         # the rulebook build itself
    python benchmarks/profile_ops.py deform_conv [--row stage3] [--dtype bf16]   # benchmarks/deform_conv.py's layer
    ... [--device cuda|cpu] [--calls 50] [--backward-on-caller] [--one-core] [--out DIR]   (DIR: chrome traces)

Each op runs on its benchmark's workload (benchmarks/splat.py, sampling.py, sparse_conv.py, deform_conv.py). For
the forward
and the forward+backward it prints, per call:
  wall    ms with a synchronisation after every call (what a lone call costs);
  host    ms to issue a call when calls are queued back to back (no synchronisation in between);
  kernels ms of GPU kernel time (device-side profiler events only: Warp's kernels and torch's);
then the profiler's table. host ~ wall with kernels << wall means the call is host-bound. On the CPU only
wall and host are printed (the kernels run on the calling thread). In autograd's default mode a CUDA backward runs
on autograd's device thread; ``--backward-on-caller`` runs it on the calling thread instead
(``torch.autograd.set_multithreading_enabled(False)``), and ``--one-core`` keeps the process on one core (the
device thread then shares the forward's caches): how much of the default mode's extra host time is its backward
running on another core.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from common import host_ms, kernel_ms, sync


def _row(args, rows, default: str) -> str:
    """``--row`` (``default`` when not given), which must name one of ``rows``."""
    row = args.row or default
    if row not in rows:
        raise SystemExit(f"--row must be one of {', '.join(rows)} for {args.op}, got {row!r}")
    return row


def splat_case(args, device):
    from splat import PC_RANGE, WORKLOADS, make_inputs

    from stgs_kernels import GridSpec, splat_gaussians

    w = WORKLOADS[args.workload]
    ins = make_inputs(w["K"], w["scale"], device)
    grid = GridSpec.from_pc_range(PC_RANGE, 0.5)

    def call():
        out = splat_gaussians(*ins, grid, mode=args.mode, support=args.support, sigma=w["sigma"],
                              algorithm=args.algorithm or "auto")
        return out if isinstance(out, torch.Tensor) else out[1]

    return (f"splat, workload {args.workload}, {args.mode}, {args.support} support, {args.algorithm or 'auto'} "
            "forward", call, list(ins))


def compat_case(args, device):
    from splat import PC_RANGE

    from stgs_kernels import GridSpec
    from stgs_kernels.compat.gaussianformer import LocalAggregator, ProbLocalAggregator

    from peers import ROWS, splat_inputs

    row = _row(args, ROWS, "splat_a")
    w = ROWS[row][1]
    grid = GridSpec.from_pc_range(PC_RANGE, 0.5)
    pts, (means, opac, sem, inv_cov), scales = splat_inputs(w["K"], w["scale"], grid, device)
    prob = w["mode"] == "probabilistic"
    agg = (ProbLocalAggregator if prob else LocalAggregator)(w["sigma"], *grid.shape, list(grid.origin),
                                                             grid.voxel_size).to(device)

    def call():
        out = agg(pts, means, opac, sem, scales, inv_cov)
        return out[0] if prob else out

    return f"compat {'Prob' if prob else ''}LocalAggregator, peers.py row {row}", call, [means, opac, sem, inv_cov]


def sampling_case(args, device):
    from sampling import IMAGE, make_inputs

    from stgs_kernels import sample_multiview

    levels, pts, cams, w = make_inputs(25_600, 13, device)
    return ("sampling, K = 25600 x 13 points, 6 cameras, 4 levels x 128 channels",
            lambda: sample_multiview(levels, pts, cams, IMAGE, w), [pts, w, *levels])


def sparse_conv_case(args, device):
    from sparse_conv import PC, make_inputs

    from stgs_kernels import gaussian_neighbours, submanifold_conv3d

    K, C = 25_600, 128
    m, f, w, _ = make_inputs(K, C, device)
    nb = gaussian_neighbours(m, 0.5, PC, 5)
    return (f"submanifold conv ({args.algorithm or 'default'} products), K = {K}, {C} -> {C}, kernel 5 (rulebook "
            "built once)", lambda: submanifold_conv3d(f, nb, w, algorithm=args.algorithm), [f, w])


def rulebook_case(args, device):
    from sparse_conv import PC, make_inputs

    from stgs_kernels import gaussian_neighbours

    m = make_inputs(25_600, 8, device)[0]
    return "rulebook build (gaussian_neighbours), K = 25600, kernel 5", lambda: gaussian_neighbours(m, 0.5, PC, 5), []


def deform_conv_case(args, device):
    from deform_conv import DTYPES, ROWS, make_inputs

    from stgs_kernels import deform_conv2d

    row = _row(args, ROWS, "stage3")
    x, offset, mask, weight, _ = make_inputs(*ROWS[row], device, DTYPES[args.dtype])
    return (f"deform_conv2d, {row} {tuple(x.shape)} in {args.dtype}, the device's plan",
            lambda: deform_conv2d(x, offset, weight, None, 1, 1, mask=mask), [x, offset, mask, weight])


CASES = {"splat": splat_case, "compat": compat_case, "sampling": sampling_case, "sparse_conv": sparse_conv_case,
         "rulebook": rulebook_case, "deform_conv": deform_conv_case}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("op", choices=sorted(CASES))
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--workload", default="a", help="splat only: a, b or c")
    p.add_argument("--mode", default="additive", help="splat only")
    p.add_argument("--support", default="ellipsoid", help="splat only: ellipsoid or cube")
    p.add_argument("--algorithm", default=None,
                   help="splat: auto, scatter or gather; sparse_conv: implicit, per_offset or gemm "
                   "(default: the device's)")
    p.add_argument("--row", default=None, help="compat: splat_a (default), splat_b, prob_a or prob_c; deform_conv: "
                   "stage3 (default) or stage4")
    p.add_argument("--dtype", default="fp32", choices=["fp32", "bf16", "fp16"],
                   help="deform_conv only: the input's and weight's dtype")
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--backward-on-caller", action="store_true",
                   help="every backward on the calling thread (autograd's multithreading off)")
    p.add_argument("--one-core", action="store_true",
                   help="the process and every thread it starts (autograd's device threads too) on one core: the "
                        "default mode's backward then shares the forward's caches (Linux)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    device = torch.device(args.device)
    if args.one_core:
        if not hasattr(os, "sched_setaffinity"):
            p.error("--one-core needs os.sched_setaffinity (Linux)")
        # before any thread starts: the threads made later inherit the mask
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    if args.backward_on_caller:
        torch.autograd.set_multithreading_enabled(False)
    title, call, inputs = CASES[args.op](args, device)
    if args.backward_on_caller:
        title += ", backward on the calling thread"
    if args.one_core:
        title += ", on one core"
    grad = None

    def fwd():
        with torch.no_grad():
            call()

    def fwd_bwd():
        nonlocal grad
        out = call()
        if grad is None:
            grad = torch.randn_like(out)
        torch.autograd.grad(out, inputs, grad)

    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    n = args.calls
    # an op without differentiable inputs (the rulebook) has only the forward
    for name, fn in (("forward", fwd), ("forward+backward", fwd_bwd))[:2 if inputs else 1]:
        for _ in range(3):
            fn()
        sync(device)
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
            sync(device)
        wall = (time.perf_counter() - t0) / n * 1e3
        host = host_ms(fn, device, n)
        line = f"\n== {name} ({title}) on {device}: wall {wall:.3f} ms, host {host:.3f} ms"
        with profile(activities=activities) as prof:
            for _ in range(10):
                fn()
            sync(device)
        if device.type == "cuda":
            line += f", kernels {kernel_ms(prof, 10):.3f} ms"
        print(line + " per call")
        sort = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
        print(prof.key_averages().table(sort_by=sort, row_limit=25, max_name_column_width=60))
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            prof.export_chrome_trace(os.path.join(args.out, f"trace_{args.op}_{name.replace('+', '_')}.json"))


if __name__ == "__main__":
    main()
