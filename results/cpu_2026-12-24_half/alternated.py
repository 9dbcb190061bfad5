"""sample_multiview on the CPU at benchmarks/sampling.py's workload: float32 features, bfloat16 features read as
stored, and bfloat16 features copied to float32 first, calls alternated (7 of each), medians in ms. Its output:
alternated.log.

    python results/cpu_2026-12-24_half/alternated.py
"""

import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "benchmarks"))
from sampling import IMAGE, make_inputs  # noqa: E402

from stgs_kernels import sample_multiview  # noqa: E402


def main():
    """Time the three ways and print their medians."""
    levels, pts, cams, w = make_inputs(25600, 13, "cpu")
    half = [t.detach().to(torch.bfloat16).requires_grad_() for t in levels]
    go = torch.randn(1, 25600, 128)

    def fwd_bwd(lv, upcast=False):
        t = time.perf_counter()
        out = sample_multiview([x.float() for x in lv] if upcast else lv, pts, cams, IMAGE, w).to(lv[0].dtype)
        torch.autograd.grad(out, [pts, w, *lv], go.to(out.dtype))
        return time.perf_counter() - t

    def fwd(lv, upcast=False):
        t = time.perf_counter()
        with torch.no_grad():
            sample_multiview([x.float() for x in lv] if upcast else lv, pts, cams, IMAGE, w).to(lv[0].dtype)
        return time.perf_counter() - t

    cases = {"float32": (levels, False), "bfloat16 as stored": (half, False),
             "bfloat16 copied to float32": (half, True)}
    for lv, up in cases.values():  # warm-up
        fwd_bwd(lv, up)
    times = {f"{name} {kind}": [] for name in cases for kind in ("fwd", "fwd+bwd")}
    for _ in range(7):
        for name, (lv, up) in cases.items():
            times[f"{name} fwd"].append(fwd(lv, up))
            times[f"{name} fwd+bwd"].append(fwd_bwd(lv, up))
    for key, v in times.items():
        print(f"{key}: {1000 * statistics.median(v):.0f} ms", [round(1000 * x) for x in v])


if __name__ == "__main__":
    main()
