"""How far each op's outputs and gradients are from float64, per payload dtype (float32, bfloat16, float16).

    python benchmarks/accuracy.py [--device cpu|cuda] [--json results/accuracy_cpu.json]

For every op: fresh random inputs of a realistic size, the payload (the features an op sums; the deformable
convolution's input and weight) in the dtype under test and the geometry in float32, as a user passes them; then the
same values (the payload already rounded to its dtype) through the op in float64, whose agreement with the pure-torch
references the tests hold at 1e-9. Reported per op and dtype: the largest difference of the output, and of any
gradient of a random weighted sum of the outputs, each relative to the largest magnitude of its float64 twin; and the
dtype's unit roundoff, the error of rounding once.
"""

from __future__ import annotations

import argparse
import time

import torch

from stgs_kernels import (
    GridSpec,
    deform_conv2d,
    gaussian_neighbours,
    sample_multiview,
    splat_gaussians,
    submanifold_conv3d,
)
from stgs_kernels.compat.sparse4d import deformable_aggregation
from stgs_kernels.testing import random_levels, random_points, surround_lidar2img

from common import device_name, write_json

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
ROUNDOFF = {"float32": 2.0 ** -24, "bfloat16": 2.0 ** -8, "float16": 2.0 ** -11}
IMG = (96, 160)
SHAPES = [(24, 40), (12, 20), (6, 10)]
PC = [-20.0, -20.0, -4.0, 20.0, 20.0, 4.0]


def _splat(mode):
    def make(gen):
        K, C = 4000, 18
        m = torch.rand(1, K, 3, generator=gen, dtype=torch.float64) * torch.tensor([30.0, 30.0, 6.0]) - \
            torch.tensor([15.0, 15.0, 3.0])
        s = torch.rand(1, K, 3, generator=gen, dtype=torch.float64) * 0.56 + 0.08
        r = torch.randn(1, K, 4, generator=gen, dtype=torch.float64)
        a = torch.rand(1, K, generator=gen, dtype=torch.float64)
        f = torch.randn(1, K, C, generator=gen, dtype=torch.float64)
        if mode == "probabilistic":
            f = f.softmax(-1)
        grid = GridSpec.from_pc_range([-16, -16, -4, 16, 16, 4], 0.5)
        return [m, s, r, a, f], (4,), lambda m, s, r, a, f: splat_gaussians(m, s, r, a, f, grid, mode=mode)
    return make


def _multiview(gen):
    Q, P, N, C, G = 2000, 8, 4, 64, 4
    cams = surround_lidar2img(1, N, IMG, generator=gen)
    pts = random_points(1, Q, P, extent=15.0, generator=gen)
    levels = random_levels(1, N, C, SHAPES, generator=gen)
    w = torch.rand(1, Q, P, N, len(SHAPES), G, generator=gen, dtype=torch.float64)
    return [levels, pts, cams, w], (0,), lambda lv, p, c, w: sample_multiview(lv, p, c.detach(), IMG, w)


def _aggregation(gen):
    P, N, C, G = 4000, 4, 64, 4
    S = sum(h * w for h, w in SHAPES)
    feat = torch.randn(1, N, S, C, generator=gen, dtype=torch.float64)
    locs = torch.rand(1, P, N, 2, generator=gen, dtype=torch.float64)
    w = torch.rand(1, P, N, len(SHAPES), G, generator=gen, dtype=torch.float64)
    shapes = torch.tensor(SHAPES)
    sizes = shapes[:, 0] * shapes[:, 1]
    start = sizes.cumsum(0) - sizes
    return [feat, locs, w], (0,), lambda f, loc, w: deformable_aggregation(f, shapes, start, loc, w)


def _conv(gen):
    K, C_in, C_out = 6000, 64, 64
    lo, hi = torch.tensor(PC[:3], dtype=torch.float64), torch.tensor(PC[3:], dtype=torch.float64)
    m = torch.rand(1, K, 3, generator=gen, dtype=torch.float64) * (hi - lo) + lo
    f = torch.randn(1, K, C_in, generator=gen, dtype=torch.float64)
    w = torch.randn(27, C_in, C_out, generator=gen, dtype=torch.float64) / (27 * C_in) ** 0.5

    def run(f, m, w):
        return submanifold_conv3d(f, gaussian_neighbours(m.detach(), 0.5, PC, 3), w)
    return [f, m, w], (0, 2), run


def _deform(gen):
    B, C, H, W, C_out = 2, 64, 24, 40, 64
    x = torch.randn(B, C, H, W, generator=gen, dtype=torch.float64)
    offset = torch.randn(B, 18, H, W, generator=gen, dtype=torch.float64)
    mask = torch.rand(B, 9, H, W, generator=gen, dtype=torch.float64)
    weight = torch.randn(C_out, C, 3, 3, generator=gen, dtype=torch.float64) / (9 * C) ** 0.5
    return [x, offset, weight, mask], (0, 2), lambda x, o, w, m: deform_conv2d(x, o, w, padding=1, mask=m)


OPS = {"splat_gaussians (additive)": _splat("additive"), "splat_gaussians (probabilistic)": _splat("probabilistic"),
       "sample_multiview": _multiview, "deformable_aggregation (compat.sparse4d)": _aggregation,
       "submanifold_conv3d": _conv, "deform_conv2d": _deform}


def _cast(t, dtype, device):
    if isinstance(t, list):
        return [_cast(x, dtype, device) for x in t]
    return t.detach().to(device=device, dtype=dtype).requires_grad_(t.is_floating_point())


def _outputs(out) -> tuple:
    return tuple(o for o in (out if isinstance(out, tuple) else (out,)) if o.is_floating_point())


def _leaves(args) -> list:
    return [x for a in args for x in (a if isinstance(a, list) else [a]) if x.requires_grad]


def _run(fn, args, seed=0):
    outs = _outputs(fn(*args))
    gen = torch.Generator().manual_seed(seed)
    total = sum((o.double() * torch.randn(o.shape, generator=gen, dtype=torch.float64).to(o.device)).sum()
                for o in outs)
    wrt = _leaves(args)
    grads = torch.autograd.grad(total, wrt, allow_unused=True)
    return outs, [torch.zeros_like(w) if g is None else g for w, g in zip(wrt, grads)]


def _relative(got, want) -> float:
    got, want = got.detach(), want.detach()
    scale = float(want.abs().max()) or 1.0
    return float((got.double() - want).abs().max()) / scale


def measure_op(make, dtype, device) -> dict:
    """The largest relative differences of one op's outputs and gradients at ``dtype`` from float64."""
    args, payload, fn = make(torch.Generator().manual_seed(0))
    given = [_cast(a, dtype if i in payload else torch.float32, device) for i, a in enumerate(args)]
    exact = [_cast(a, torch.float64, device) for a in given]  # the same (rounded) values in float64
    outs, grads = _run(fn, given)
    want_outs, want_grads = _run(fn, exact)
    return {"output_dtype": str(outs[0].dtype).replace("torch.", ""),
            "output": max(_relative(o, w) for o, w in zip(outs, want_outs)),
            "gradients": max(_relative(g, w) for g, w in zip(grads, want_grads))}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    device = torch.device(args.device)
    rows = {}
    for name, make in OPS.items():
        rows[name] = {d: measure_op(make, DTYPES[d], device) for d in DTYPES}
        print(name, "  ".join(f"{d}: {r['output']:.1e} / {r['gradients']:.1e}" for d, r in rows[name].items()))
    write_json(args.json, {"device": device_name(device), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
                           "roundoff": ROUNDOFF, "rows": rows})


if __name__ == "__main__":
    main()
