"""``compile_kernels(device)`` loads every kernel module (at every block size) that the ops' default paths launch
on that device, so that no first call compiles: checked in a fresh process by running each public op forward and
backward after it and looking for any module Warp had to load since."""

import json
import subprocess
import sys

import pytest

SCRIPT = r"""
import json, sys
import torch
import stgs_kernels as sk
from stgs_kernels import _warp
from stgs_kernels.compat.gaussianformer import LocalAggregator
from stgs_kernels.compat.sparse4d import DeformableAggregationFunction
from stgs_kernels.render import render_voxels
from stgs_kernels.testing import random_levels, random_points, surround_lidar2img

dev = torch.device(sys.argv[1])
_warp.ensure_init()
try:  # where Warp keeps its modules (private; under warp._src in recent releases)
    from warp._src.context import user_modules
except ImportError:
    from warp.context import user_modules


def loaded():
    return {name: sorted(str(k) for k in m.execs) for name, m in user_modules.items()
            if name.startswith("stgs_kernels")}


sk.compile_kernels(dev)
before = loaded()
listed = {"stgs_kernels." + name for name in _warp.KERNEL_MODULES["cuda" if dev.type == "cuda" else "cpu"]}
unloaded = sorted(name for name in listed if not before.get(name))

torch.manual_seed(0)
grid = sk.GridSpec((-4.0, -4.0, -1.0), 0.5, (16, 16, 6))
B, K, C = 2, 40, 18
means = (torch.rand(B, K, 3) * torch.tensor([8.0, 8.0, 3.0]) + torch.tensor([-4.0, -4.0, -1.0])).to(dev)
scales = (torch.rand(B, K, 3) * 0.5 + 0.1).to(dev)
rots = torch.randn(B, K, 4).to(dev)
opac = torch.rand(B, K).to(dev)
feats = torch.rand(B, K, C).to(dev)
for t in (means, scales, rots, opac, feats):
    t.requires_grad_()
sk.splat_gaussians(means, scales, rots, opac, feats, grid).sum().backward()
occupancy, semantics = sk.splat_gaussians(means, scales, rots, opac, feats, grid, mode="probabilistic")
(occupancy.sum() + semantics.sum()).backward()

# GaussianFormer's cube support through the adapter, every voxel centre queried
agg = LocalAggregator(3.0, 16, 16, 6, [-4.0, -4.0, -1.0], 0.5).to(dev)
pts = grid.centers(device=dev).reshape(1, -1, 3)
cov = torch.diag_embed(1.0 / scales[:1].detach() ** 2).requires_grad_()
agg(pts, means[:1].detach().requires_grad_(), opac[:1].detach().requires_grad_(),
    feats[:1].detach().requires_grad_(), scales[:1].detach(), cov).sum().backward()

# sampling: projected 3D points, and Sparse4D's given locations
shapes = [(12, 20), (6, 10)]
levels = [t.to(dev).float().requires_grad_() for t in random_levels(1, 3, 32, shapes)]
cams = surround_lidar2img(1, 3, (48, 80)).float().to(dev)
pts3 = random_points(1, 30, 4, extent=10.0).float().to(dev).requires_grad_()
w = torch.rand(1, 30, 4, 3, 2, 4).to(dev).requires_grad_()
sk.sample_multiview(levels, pts3, cams, (48, 80), w).sum().backward()
pixels, visible = sk.project_points(pts3, cams, (48, 80))
pixels.sum().backward()
flat, table, start = DeformableAggregationFunction.feature_maps_format([l.detach() for l in levels])
flat.requires_grad_()
loc = torch.rand(1, 30, 3, 2, device=dev).requires_grad_()
wd = torch.rand(1, 30, 3, 2, 4, device=dev).requires_grad_()
DeformableAggregationFunction.apply(flat, table, start, loc, wd).sum().backward()

# submanifold convolution with its rulebook
pc_range = (-4.0, -4.0, -1.0, 4.0, 4.0, 2.0)
conv = sk.SubmanifoldConv3d(32, 32, 3, grid_size=0.5, pc_range=pc_range).to(dev)
x = torch.randn(1, K, 32, device=dev).requires_grad_()
conv(x, means[:1].detach()).sum().backward()

# the ray caster
labels = torch.full((1,) + grid.shape, 17, dtype=torch.long, device=dev)
labels[:, :, :, 0] = 11
render_voxels(labels, grid, cams, (48, 80))

after = loaded()
new = {name: sorted(set(keys) - set(before.get(name, []))) for name, keys in after.items()}
print(json.dumps({"unloaded": unloaded, "new": {k: v for k, v in new.items() if v}}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if __import__("torch").cuda.is_available() else []))
def test_compile_kernels_loads_what_the_ops_launch(device):
    run = subprocess.run([sys.executable, "-c", SCRIPT, device], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["unloaded"] == [], f"compile_kernels left these listed modules unloaded: {result['unloaded']}"
    assert result["new"] == {}, f"modules the ops loaded after compile_kernels: {result['new']}"
