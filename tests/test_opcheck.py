"""``torch.library.opcheck`` for every custom op of the ``stgs`` namespace, on the arguments the public functions
really pass it: each public call below runs with its ops spied on, and every recorded call is checked (schema,
fake tensor, autograd registration, dispatch). A test also asserts that no registered op is left out."""

import pytest
import torch

from stgs_kernels import (
    GridSpec,
    gaussian_neighbours,
    project_points,
    sample_multiview,
    splat_gaussians,
    splat_gaussians_cov,
    submanifold_conv3d,
)
from stgs_kernels.compat.sparse4d import deformable_aggregation
from stgs_kernels.deform_conv import custom_ops as deform_ops
from stgs_kernels.deform_conv import deform_conv2d, override_deform_conv_plan
from stgs_kernels.frames import frame_offsets
from stgs_kernels.frames import op as frames_ops
from stgs_kernels.render import custom_ops as render_ops
from stgs_kernels.render import op as render_op
from stgs_kernels.sampling import custom_ops as sampling_ops
from stgs_kernels.sparse_conv import custom_ops as conv_ops
from stgs_kernels.splat import custom_ops as splat_ops
from stgs_kernels.testing import surround_lidar2img

# module -> the names under which it holds its custom ops
OPS = {
    splat_ops: ["_splat_gaussians_grid", "_splat_gaussians_grid_backward", "_sqrt_det", "_sqrt_det_backward",
                "_splat_grid_query", "_splat_grid_query_backward",
                "_finite_rows", "_splat_grid", "_splat_grid_backward"],
    sampling_ops: ["_sample_forward", "_sample_backward", "_project", "_project_backward", "_query_keys"],
    conv_ops: ["_subm_conv", "_subm_conv_backward"],
    render_ops: ["_raycast"],
    deform_ops: ["_deform_conv2d", "_deform_conv2d_backward"],
    frames_ops: ["_frame_offsets", "_frame_offsets_backward"],
}


def _splat_calls(device):
    grid = GridSpec.from_pc_range([-3, -3, -2, 3, 3, 2], 1.0)
    gen = torch.Generator().manual_seed(0)
    m = (torch.rand(1, 12, 3, generator=gen) * 6 - 3).to(device).requires_grad_()
    s = (torch.rand(1, 12, 3, generator=gen) * 0.5 + 0.3).to(device).requires_grad_()
    r = torch.randn(1, 12, 4, generator=gen).to(device).requires_grad_()
    o = torch.rand(1, 12, generator=gen).to(device).requires_grad_()
    f = torch.randn(1, 12, 3, generator=gen).to(device).requires_grad_()
    splat_gaussians(m, s, r, o, f, grid).sum().backward()
    occ, sem = splat_gaussians(m, s, r, o, f, grid, mode="probabilistic", support="cube")
    (occ.sum() + sem.sum()).backward()
    inv = torch.eye(3, device=device).expand(1, 12, 3, 3).contiguous().requires_grad_()
    splat_gaussians_cov(m, inv, o, f, grid).sum().backward()
    splat_gaussians_cov(m, inv, o, f, grid, support="cube").sum().backward()  # its scales from the eigenvalues
    occ, sem = splat_gaussians_cov(m, inv, o, f, grid, mode="probabilistic")
    (occ.sum() + sem.sum()).backward()
    from stgs_kernels.compat.gaussianformer import LocalAggregator

    agg = LocalAggregator(3.0, *grid.shape, list(grid.origin), grid.voxel_size)
    agg(grid.centers(device).reshape(1, -1, 3)[:, ::7], m, o, f, s.detach(), inv).sum().backward()
    from stgs_kernels.compat.gaussianformer import ProbLocalAggregator

    prob = ProbLocalAggregator(3.0, *grid.shape, list(grid.origin), grid.voxel_size)
    sem, occ, density = prob(grid.centers(device).reshape(1, -1, 3)[:, ::5], m, o, f, s.detach(), inv)
    (sem.sum() + occ.sum() + density.sum()).backward()


def _sampling_calls(device):
    gen = torch.Generator().manual_seed(1)
    levels = [torch.randn(1, 2, 4, h, w, generator=gen).to(device).requires_grad_() for h, w in [(6, 8), (3, 4)]]
    points = (torch.randn(1, 10, 2, 3, generator=gen) * 4).to(device).requires_grad_()
    weights = torch.rand(1, 10, 2, 2, 2, 2, generator=gen).to(device).requires_grad_()
    cams = surround_lidar2img(1, 2, (24, 32), dtype=torch.float32).to(device)
    for feature_grad in ("scatter", "gather"):
        sample_multiview(levels, points, cams, (24, 32), weights, feature_grad=feature_grad).square().sum().backward()
    from stgs_kernels.sampling import override_sample_plan

    wide = [torch.randn(1, 2, 8, h, w, generator=gen).to(device).requires_grad_() for h, w in [(6, 8), (3, 4)]]
    with override_sample_plan(vector_backward=True):  # the vector backward (groups of 4 channels), both ways
        for feature_grad in ("scatter", "gather"):
            sample_multiview(wide, points, cams, (24, 32), weights, feature_grad=feature_grad).square().sum().backward()
    pixels, _ = project_points(points, cams, (24, 32))
    pixels.square().sum().backward()
    flat = torch.randn(1, 2, 30, 4, generator=gen).to(device).requires_grad_()
    locs = torch.rand(1, 5, 2, 2, generator=gen).to(device).requires_grad_()
    w = torch.rand(1, 5, 2, 2, 2, generator=gen).to(device).requires_grad_()
    deformable_aggregation(flat, torch.tensor([[4, 6], [2, 3]]), torch.tensor([0, 24]), locs, w).sum().backward()


def _conv_calls(device):
    means = (torch.rand(1, 40, 3, generator=torch.Generator().manual_seed(2)) * 6 - 3).to(device)
    nb = gaussian_neighbours(means, 1.0, [-4, -4, -4, 4, 4, 4], 3)
    x = torch.randn(1, 40, 4, device=device, requires_grad=True)
    w = torch.randn(27, 4, 5, device=device, requires_grad=True)
    algorithms = ["per_offset", "implicit"] + (["gemm"] if device.type == "cuda" else [])
    for algorithm in algorithms:
        submanifold_conv3d(x, nb, w, algorithm=algorithm).square().sum().backward()


def _deform_calls(device):
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(2, 4, 5, 6, generator=gen).to(device).requires_grad_()
    offset = torch.randn(2, 36, 3, 3, generator=gen).to(device).requires_grad_()
    mask = torch.rand(2, 18, 3, 3, generator=gen).to(device).requires_grad_()
    w = torch.randn(4, 2, 3, 3, generator=gen).to(device).requires_grad_()  # groups = 2
    b = torch.randn(4, generator=gen).to(device).requires_grad_()
    w1 = torch.randn(4, 4, 3, 3, generator=gen).to(device).requires_grad_()  # groups = 1: runs of 4 channels
    offset1 = torch.randn(2, 18, 5, 6, generator=gen).to(device).requires_grad_()  # stride 1
    mask1 = torch.rand(2, 9, 5, 6, generator=gen).to(device).requires_grad_()
    # either layout on either device, channels last with the input's gradient gathered or by 4-channel atomics
    for channels_last, atomics in ((False, False), (True, False), (True, True)):
        with override_deform_conv_plan(channels_last=channels_last, input_grad_atomics=atomics):
            deform_conv2d(x, offset, w1 if atomics else w, b, 2, 1, mask=mask).square().sum().backward()
            with override_deform_conv_plan(chunk_bytes=400):  # runs of one image's pixels
                deform_conv2d(x, offset, w1 if atomics else w, None, 2, 1).square().sum().backward()
            # a channels-last input: the output and the input's gradient laid out so
            deform_conv2d(x.contiguous(memory_format=torch.channels_last), offset1, w1 if atomics else w, b, 1, 1,
                          mask=mask1).square().sum().backward()


def _frames_calls(device):
    gen = torch.Generator().manual_seed(4)
    local, scales, rotations = (torch.randn(1, 5, *shape, generator=gen).to(device).requires_grad_()
                                for shape in ((3, 3), (3,), (4,)))
    frame_offsets(local, scales, rotations).square().sum().backward()
    frame_offsets(local.detach(), scales, rotations).square().sum().backward()  # no gradient for the points


def _render_calls(device):
    grid = GridSpec.from_pc_range([-4, -4, -2, 4, 4, 2], 1.0)
    labels = torch.full((1, *grid.shape), 17, dtype=torch.long, device=device)
    labels[0, :, :, 0] = 11
    render_op.render_voxels(labels, grid, surround_lidar2img(1, 2, (12, 16), dtype=torch.float32).to(device),
                            (12, 16))


def _record(monkeypatch, device) -> dict:
    calls = {}
    for module, names in OPS.items():
        for name in names:
            real = getattr(module, name)

            def spy(*args, _real=real, _name=name, **kwargs):
                calls.setdefault(_name, []).append(args)
                return _real(*args, **kwargs)
            monkeypatch.setattr(module, name, spy)
    from stgs_kernels.sampling import override_sample_plan

    with override_sample_plan(order_min_rows=1):  # the small calls below order their rows too
        for run in (_splat_calls, _sampling_calls, _conv_calls, _render_calls, _deform_calls, _frames_calls):
            run(device)
    return calls


def _op_name(module, name: str) -> str:
    return getattr(module, name).name.split("::")[-1]


def test_every_registered_op_is_listed():
    registered = {n for n in dir(torch.ops.stgs) if not n.startswith("_") and n not in ("name",)}
    listed = {_op_name(module, name) for module, names in OPS.items() for name in names}
    assert listed == registered, (registered - listed, listed - registered)


@pytest.mark.parametrize("name", [name for names in OPS.values() for name in names])
def test_opcheck(monkeypatch, device, name):
    calls = _record(monkeypatch, device)
    monkeypatch.undo()
    assert calls.get(name), f"no public call reached {name}"
    module = next(m for m, names in OPS.items() if name in names)
    op = getattr(torch.ops.stgs, _op_name(module, name)).default
    seen = set()
    for args in calls[name]:
        # a call's key: its tensors' shapes and dtypes and its other arguments (plans among them), lists of
        # tensors by their length
        key = tuple((tuple(a.shape), a.dtype) if isinstance(a, torch.Tensor) else
                    len(a) if isinstance(a, list) and a and isinstance(a[0], torch.Tensor) else
                    tuple(a) if isinstance(a, list) else a for a in args)
        if key in seen:
            continue
        seen.add(key)
        # detached copies: opcheck marks what it needs as requiring grad itself
        clean = [a.detach().clone() if isinstance(a, torch.Tensor) else
                 [t.detach().clone() for t in a] if isinstance(a, list) and a and isinstance(a[0], torch.Tensor) else a
                 for a in args]
        torch.library.opcheck(op, tuple(clean))
