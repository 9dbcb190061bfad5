"""Benchmark the modulated deformable convolution (DCNv2) against torchvision's op, in one run.

    python benchmarks/deform_conv.py                      # CPU, or CUDA when present
    python benchmarks/deform_conv.py --device cuda --json results/deform_conv_cuda.json
    python benchmarks/deform_conv.py --precisions fp32,bf16 --variants chunk_bytes=16777216,conv_products=0

Workload: the 3 x 3 DCN layers of the paper's ResNet-101-DCN (GaussianFormer's caffe-style backbone, the
stride in the first 1 x 1 conv) at 6 cameras of 864 x 1600: ``stage3`` = 256 -> 256 channels at 54 x 100
(stride 16), ``stage4`` = 512 -> 512 channels at 27 x 50 (stride 32); one offset group, offsets of about a
pixel, a sigmoid mask, no bias. ``fwd+bwd`` = the call and ``out.backward(grad)`` (gradients of input, offset,
mask and weight), autograd's default mode; peak memory above the inputs. Precisions: ``fp32`` (full float32
products), ``tf32`` (``torch.backends.cuda.matmul.allow_tf32``: both ops' products on TF32 tensor cores),
``bf16`` / ``fp16`` (input and weight in that dtype, offsets and mask float32 for ours; torchvision's op runs
them where its build has a kernel, else the row records why not).
"""

from __future__ import annotations

import argparse
import time

import torch

from stgs_kernels import deform_conv2d
from stgs_kernels.deform_conv import DeformConvPlan, override_deform_conv_plan

from common import device_name, host_and_kernel_ms, measure, plan_fields, print_table, with_graphed_ops, write_json

ROWS = {"stage3": (6, 256, 54, 100), "stage4": (6, 512, 27, 50)}
SMALL = {"stage3": (2, 16, 12, 20), "stage4": (2, 32, 6, 10)}
DTYPES = {"fp32": torch.float32, "tf32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def make_inputs(B, C, H, W, device, dtype, seed=0):
    """input ``[B, C, H, W]``, offset ``[B, 18, H, W]`` (about a pixel), mask ``[B, 9, H, W]`` in (0, 1),
    weight ``[C, C, 3, 3]``, all requiring grad, and an output gradient."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(B, C, H, W, generator=gen)
    offset = torch.randn(B, 18, H, W, generator=gen)
    mask = torch.rand(B, 9, H, W, generator=gen)
    weight = torch.randn(C, C, 3, 3, generator=gen) / (9 * C) ** 0.5
    grad = torch.randn(B, C, H, W, generator=gen)
    half = dict(device=device, dtype=dtype)
    geo = dict(device=device, dtype=torch.float32)
    return (x.to(**half).requires_grad_(), offset.to(**geo).requires_grad_(), mask.to(**geo).requires_grad_(),
            weight.to(**half).requires_grad_(), grad.to(**half))


def _calls(op, x, offset, mask, weight, grad):
    def fwd():
        with torch.no_grad():
            return op(x, offset, weight, None, 1, 1, mask=mask)

    def fwd_bwd():
        op(x, offset, weight, None, 1, 1, mask=mask).backward(grad)
    return fwd, fwd_bwd


def _profile(fwd, fwd_bwd, label: str) -> None:
    from torch.profiler import ProfilerActivity, profile

    fwd_bwd()
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if torch.cuda.is_available() else [])
    with profile(activities=activities) as prof:
        fwd_bwd()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
    print(f"\n== {label}: one forward+backward of ours")
    print(prof.key_averages().table(sort_by="self_device_time_total" if torch.cuda.is_available() else
                                    "self_cpu_time_total", row_limit=14, max_name_column_width=60))


def _set_tf32(on: bool):
    torch.backends.cuda.matmul.allow_tf32 = on
    torch.backends.cudnn.allow_tf32 = on


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--rows", default="stage3,stage4")
    p.add_argument("--precisions", default=None, help="comma list of fp32,tf32,bf16,fp16 (default: all on CUDA, "
                                                      "fp32 on the CPU)")
    p.add_argument("--variants", default="", help="comma list of DeformConvPlan fields FIELD=INT (several joined by "
                                                  "+), each timed as a row besides the default plan")
    p.add_argument("--graphed-ops", action="store_true",
                   help="also time our op replayed as CUDA graphs (stgs_kernels.cuda_graphs), a row of its own")
    p.add_argument("--repeats", type=int, default=None, help="timed runs (default 20 on CUDA, 2 on the CPU)")
    p.add_argument("--small", action="store_true", help="small sizes (a smoke run)")
    p.add_argument("--no-torchvision", action="store_true")
    p.add_argument("--profile", action="store_true",
                   help="then print the kernels of one forward+backward of ours per row and precision (torch.profiler)")
    p.add_argument("--host-times", action="store_true",
                   help="also the host's time to issue one call and the GPU's kernel time for it, per row")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    try:
        variants = [(v, plan_fields(DeformConvPlan, v.split("+"))) for v in filter(None, args.variants.split(","))]
    except ValueError as e:
        p.error(f"--variants: {e}")
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    repeats = args.repeats or (20 if cuda else 2)
    precisions = args.precisions.split(",") if args.precisions else (list(DTYPES) if cuda else ["fp32"])
    tv = None
    if not args.no_torchvision:
        try:
            import torchvision.ops as tv
        except ImportError:
            print("torchvision is not installed: its rows are left out")
    results = {"device": device_name(device), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "torchvision": None if tv is None else __import__("torchvision").__version__, "rows": []}
    print(f"deformable convolution (3 x 3, stride 1, padding 1, one offset group, mask) on {results['device']}, "
          f"median of {repeats}; peak MB above the inputs")
    tf32_before = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    try:
        for row in args.rows.split(","):
            B, C, H, W = (SMALL if args.small else ROWS)[row]
            table = []
            for precision in precisions:
                _set_tf32(precision == "tf32")
                inputs = make_inputs(B, C, H, W, device, DTYPES[precision])
                impls = [("stgs", deform_conv2d, {})]
                impls += [(f"stgs {v}", deform_conv2d, fields) for v, fields in variants]
                if args.graphed_ops and cuda:
                    impls.append(("stgs graphed ops", with_graphed_ops(deform_conv2d), {}))
                if tv is not None:
                    impls.append(("torchvision", tv.deform_conv2d, {}))
                for name, op, fields in impls:
                    label = f"{precision} {name}"
                    try:
                        with override_deform_conv_plan(**fields):
                            r = measure(*_calls(op, *inputs), device, repeats, warmup=2)
                    except (RuntimeError, NotImplementedError) as e:
                        print(f"{label}: {str(e).splitlines()[0]}")
                        results["rows"].append({"row": row, "impl": name, "precision": precision,
                                                "error": str(e).splitlines()[0]})
                        continue
                    if args.host_times:
                        with override_deform_conv_plan(**fields):
                            fwd, fwd_bwd = _calls(op, *inputs)
                            r["host"] = {"forward": host_and_kernel_ms(fwd, device),
                                         "forward_backward": host_and_kernel_ms(fwd_bwd, device)}
                        print(f"{label}: host / kernels ms, " + ", ".join(
                            f"{kind} " + " / ".join("-" if v is None else f"{v:.2f}" for v in times.values())
                            for kind, times in r["host"].items()))
                    table.append((label, r))
                    results["rows"].append({"row": row, "shape": [B, C, H, W], "impl": name, "precision": precision,
                                            **r})
                if args.profile:
                    for name, op, fields in impls:
                        if name.startswith("stgs") and "graphed" not in name:
                            with override_deform_conv_plan(**fields):
                                _profile(*_calls(op, *inputs), f"{row} {precision} {name}")
                del inputs
            print(f"\n{row}: input {[B, C, H, W]}")
            print_table(table, width=34)
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32_before
    write_json(args.json, results)


if __name__ == "__main__":
    main()
