"""Multi-camera deformable sampling: fast ops against the grid_sample reference, gradients, edge cases."""

import inspect

import pytest
import torch

from stgs_kernels import project_points, sample_multiview
from stgs_kernels.sampling import flatten_levels
from stgs_kernels.sampling import reference as ref
from stgs_kernels.sampling.op import unflatten_levels
from stgs_kernels.testing import capture_cuda_graph, surround_lidar2img

from helpers import IMG, SHAPES, as_double_cpu, assert_close, make_inputs


@pytest.mark.parametrize("B,Q,P,N,C,G,shapes", [
    (1, 1, 1, 1, 1, 1, [(5, 7)]),
    (2, 40, 3, 4, 8, 2, SHAPES),
    (1, 200, 2, 6, 12, 3, SHAPES),
    (3, 17, 4, 2, 16, 16, [(6, 9), (1, 1)]),
])
def test_forward_matches_reference(device, B, Q, P, N, C, G, shapes):
    levels, pts, cams, w = make_inputs(B, Q, P, N, C, G, device, shapes)
    out = sample_multiview(levels, pts, cams, IMG, w)
    expected = ref.sample_multiview(*as_double_cpu(levels, pts, cams, w)[:3], IMG, w.detach().double().cpu())
    assert out.shape == (B, Q, C) and out.dtype == torch.float32 and out.device.type == device.type
    assert_close(out, expected, rtol=1e-4, atol=1e-5, what="sample_multiview")


def test_inputs_exercise_visibility_and_overlap():
    # guards the other tests: the random scenes must hold invisible points, points seen by one camera
    # and points seen by two (overlapping cameras)
    levels, pts, cams, w = make_inputs(1, 2000, 1, 6, 4, 1, "cpu", seed=0)
    _, visible = ref.project_points(pts.detach(), cams, IMG)
    seen = visible.sum(-1)
    for k in (0, 1, 2):
        assert (seen == k).any(), f"no point seen by {k} cameras"


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_project_points_matches_reference(device, dtype):
    _, pts, cams, _ = make_inputs(2, 300, 3, 5, 1, 1, device, dtype=dtype)
    pixels, visible = project_points(pts, cams, IMG)
    p64, c64 = pts.detach().double().cpu().requires_grad_(), cams.double().cpu()
    exp_pixels, exp_visible = ref.project_points(p64, c64, IMG)
    assert visible.dtype == torch.bool and tuple(visible.shape) == (2, 300, 3, 5)
    assert torch.equal(visible.cpu(), exp_visible)
    assert pixels.dtype == dtype
    go = torch.randn(pixels.shape, dtype=torch.float64)
    if dtype == torch.float64:
        grad = torch.autograd.grad(pixels, pts, go.to(pixels))[0]
        exp_grad = torch.autograd.grad(exp_pixels, p64, go)[0]
        assert_close(pixels, exp_pixels, rtol=1e-9, atol=1e-9, what="pixels")
        assert_close(grad, exp_grad, rtol=1e-9, atol=1e-6, what="pixel grad")
        return
    # float32: behind a camera the depth is clamped to eps, so pixels carry the projection's cancellation
    # error divided by eps (tens of pixels); compare where the depth is well away from 0 (float64 covers
    # the rest exactly), and only let those pixels carry gradient
    m = c64[:, None, None]
    depth = (m[..., 2, :3] * p64.detach()[..., None, :]).sum(-1) + m[..., 2, 3]  # [B, Q, P, N]
    front = depth > 0.1
    assert front.float().mean() > 0.2 and (~front).any()
    assert_close(pixels.cpu()[front], exp_pixels.detach()[front], rtol=1e-4, atol=1e-3, what="pixels in front")
    go = go * front[..., None]
    grad = torch.autograd.grad(pixels, pts, go.to(pixels))[0].double().cpu()
    exp_grad = torch.autograd.grad(exp_pixels, p64, go)[0]
    assert_close(grad, exp_grad, rtol=1e-3, atol=1e-3, what="pixel grad")


def test_gradients_match_reference(device):
    levels, pts, cams, w = make_inputs(2, 60, 3, 4, 8, 2, device)
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64)
    grads = torch.autograd.grad(out, [pts, w, *levels], go.to(out))
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp = ref.sample_multiview(l64, p64, c64, IMG, w64)
    exp_grads = torch.autograd.grad(exp, [p64, w64, *l64], go)
    names = ["points", "weights"] + [f"features[{i}]" for i in range(len(levels))]
    for name, a, e in zip(names, grads, exp_grads):
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=name)


@pytest.mark.parametrize("which", ["features", "geometry", "points"])
def test_only_the_gradients_asked_for(device, which):
    # features without gradient (the model's history frames), or points and weights without gradient: the
    # remaining gradients must equal the reference's, and the op must still run when nothing but one input
    # needs a gradient
    levels, pts, cams, w = make_inputs(2, 50, 3, 4, 8, 2, device, seed=21)
    if which == "features":
        levels = [t.detach() for t in levels]
        inputs = [pts, w]
    elif which == "geometry":
        pts, w = pts.detach(), w.detach()
        inputs = list(levels)
    else:
        levels, w = [t.detach() for t in levels], w.detach()
        inputs = [pts]
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    grads = torch.autograd.grad(out, inputs, go.to(out))
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp = ref.sample_multiview(l64, p64, c64, IMG, w64)
    ref_inputs = {"features": [p64, w64], "geometry": l64, "points": [p64]}[which]
    exp_grads = torch.autograd.grad(exp, ref_inputs, go)
    for i, (a, e) in enumerate(zip(grads, exp_grads)):
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=f"{which} grad {i}")


@pytest.mark.parametrize("vector", [True, False])
@pytest.mark.parametrize("sliced", [True, False])
@pytest.mark.parametrize("C,G", [(8, 2), (12, 3), (5, 1), (3, 3), (1, 1), (128, 4), (130, 2), (48, 16), (64, 2)])
def test_gpu_channel_layout_on_the_cpu(monkeypatch, C, G, sliced, vector, sample_plan_variant):
    # the CUDA layouts run by the CPU backend, so that every CI run checks their indexing: the forward's
    # 4 channels a thread, strided by ceil(C / 4) (clamped copies never written) or as 4-vectors (where C and
    # C / G are multiples of 4: (8, 2), (128, 4), (64, 2)), and the backward's block of 32 lanes per query
    # row (Warp's cooperative CPU blocks), with C not a multiple of 4, C < 4, fewer channels in a group than
    # lanes (48, 16), more (130, 2), and group counts that do not fill a reduction of 4; each with a row's
    # points spread over threads and blocks as on the GPU (one per point, the forward adding its sums) and
    # walked by one
    import warp as wp

    from stgs_kernels.sampling import custom_ops

    sample_plan_variant(block_forward=False, vector_forward=vector, point_slices=0 if sliced else 1,
                        serial_backward=False)
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    assert custom_ops.BACKWARD_LANES == 32
    levels, pts, cams, w = make_inputs(2, 30, 3, 4, C, G, "cpu", seed=22)
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    grads = torch.autograd.grad(out, [pts, w, *levels], go.to(out))
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp = ref.sample_multiview(l64, p64, c64, IMG, w64)
    assert_close(out, exp, rtol=1e-4, atol=1e-4, what="forward")
    exp_grads = torch.autograd.grad(exp, [p64, w64, *l64], go)
    for i, (a, e) in enumerate(zip(grads, exp_grads)):
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=f"grad {i}")
    # the geometry-only kernel (features without gradient) in the same layout
    out2 = sample_multiview([t.detach() for t in levels], pts, cams, IMG, w)
    for what, a, e in zip(("points", "weights"), torch.autograd.grad(out2, [pts, w], go.to(out)), exp_grads):
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=f"geometry-only {what}")


def test_point_slices_stay_within_int32():
    import dataclasses

    from stgs_kernels.sampling import plan_sample
    from stgs_kernels.sampling.custom_ops import _point_slices

    gpu = plan_sample("cuda")
    assert _point_slices(plan_sample("cpu"), 13, 25_600, 32) == 1  # the CPU walks a row's points in one thread
    assert _point_slices(dataclasses.replace(gpu, point_slices=4), 13, 25_600, 32) == 4
    assert _point_slices(gpu, 13, 25_600, 32) == 13
    assert _point_slices(gpu, 13, 2 ** 31 // (13 * 32), 32) == 13
    assert _point_slices(gpu, 13, 2 ** 31 // (13 * 32) + 1, 32) == 1


def test_query_order_is_a_batch_major_spatial_permutation(device):
    from stgs_kernels.sampling import op

    _, pts, _, _ = make_inputs(3, 700, 4, 1, 1, 1, device, seed=23)
    pts = pts.detach().clone()
    pts[0, 5] = float("nan")  # a query of NaN points still gets a place
    order = op.query_order(pts)
    assert order.dtype == torch.int32 and order.device.type == device.type
    assert torch.equal(order.sort().values.cpu().long(), torch.arange(3 * 700))
    assert torch.equal(order.cpu().long() // 700, torch.arange(3).repeat_interleave(700))  # batch-major
    # along the curve, consecutive queries lie much closer together than in the given (random) order
    c = pts.cpu().mean(2).reshape(-1, 3).nan_to_num()
    step = lambda idx: (c[idx[1:]] - c[idx[:-1]]).norm(dim=-1).median()  # noqa: E731
    assert step(order.cpu().long()) < 0.4 * step(torch.arange(3 * 700))
    assert op.query_order(pts[:, :10]).numel() == 0  # few rows: taken as they come


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("B,Q", [(1, 1), (2, 700), (3, 33)])
def test_query_keys_match_the_reference(device, B, Q, dtype):
    # stgs::query_keys against the torch spelling: fresh points, a far-out query (cells clamped), boxes of any size
    from stgs_kernels.sampling import custom_ops
    from stgs_kernels.sampling import reference as sref

    gen = torch.Generator().manual_seed(B * 1000 + Q)
    c = (torch.randn(B, Q, 3, generator=gen, dtype=torch.float64) * torch.tensor([30.0, 30.0, 2.0])).to(dtype)
    c[0, 0] = torch.tensor([1e30, -1e30, 0.0], dtype=dtype)  # far out: cells clamped
    lo = c.amin(1)
    span = (c.amax(1) - lo).clamp_min(1e-6)
    got = custom_ops._query_keys(c.reshape(B * Q, 3).to(device), lo.to(device), span.to(device))
    assert got.dtype == torch.int64 and got.device.type == device.type
    assert torch.equal(got.cpu(), sref.query_keys(c, lo, span))


@pytest.mark.parametrize("gpu_layout", [False, "strided", "vector"])
@pytest.mark.parametrize("B,Q,P,N,C,G", [(2, 40, 3, 4, 8, 2), (1, 200, 2, 6, 12, 3), (3, 17, 1, 2, 5, 1)])
def test_rows_taken_in_spatial_order(monkeypatch, device, B, Q, P, N, C, G, gpu_layout, sample_plan_variant):
    # the kernels take the rows in query_order's order: every row must still be computed once, with its
    # own batch's cameras and features, forward and every gradient (NaN points included); on the CPU also in
    # the GPU's layout (a thread and a block per point of a row, see test_gpu_channel_layout_on_the_cpu)
    from stgs_kernels.sampling import op

    if gpu_layout:
        if device.type != "cpu":
            pytest.skip("the GPU's layout is the default there")
        import warp as wp

        sample_plan_variant(block_forward=False, vector_forward=gpu_layout == "vector", point_slices=0)
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    sample_plan_variant(order_min_rows=1)
    levels, pts, cams, w = make_inputs(B, Q, P, N, C, G, device, seed=24)
    with torch.no_grad():
        pts[0, 3] = float("nan")
    assert op.query_order(pts, 1).numel() == B * Q
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    grads = list(torch.autograd.grad(out, [pts, w, *levels], go.to(out)))
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp = ref.sample_multiview(l64, p64, c64, IMG, w64)
    assert_close(out, exp, rtol=1e-4, atol=1e-5, what="forward")
    exp_grads = list(torch.autograd.grad(exp, [p64, w64, *l64], go))
    # NaN points get a zero gradient (the reference's is NaN there)
    assert torch.equal(grads[0][0, 3].cpu(), torch.zeros(P, 3))
    grads[0][0, 3] = exp_grads[0][0, 3] = 0
    for i, (a, e) in enumerate(zip(grads, exp_grads)):
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=f"grad {i}")


def test_gradients_realistic_size(device):
    # 2,000 queries x 4 points, 6 cameras, 3 levels of 32 channels in 4 groups
    levels, pts, cams, w = make_inputs(1, 2000, 4, 6, 32, 4, device, shapes=[(16, 24), (8, 12), (4, 6)])
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, generator=torch.Generator().manual_seed(3)).to(out)
    grads = torch.autograd.grad(out, [pts, w, *levels], go)
    ref_in = [[t.detach().requires_grad_() for t in levels], pts.detach().requires_grad_(), cams,
              w.detach().requires_grad_()]
    exp = ref.sample_multiview(ref_in[0], ref_in[1], ref_in[2], IMG, ref_in[3])
    assert_close(out, exp, rtol=1e-4, atol=1e-4, what="forward")
    exp_grads = torch.autograd.grad(exp, [ref_in[1], ref_in[3], *ref_in[0]], go)
    for i, (a, e) in enumerate(zip(grads, exp_grads)):
        assert_close(a, e, rtol=1e-3, atol=1e-3, what=f"grad {i}")


def test_gradcheck_float64(device):
    levels, pts, cams, w = make_inputs(1, 3, 2, 3, 4, 2, device, shapes=[(4, 6), (2, 3)], dtype=torch.float64,
                                       extent=6.0, seed=1)

    def fn(p, weights, l0, l1):
        return sample_multiview([l0, l1], p, cams, IMG, weights)

    assert torch.autograd.gradcheck(fn, (pts, w, *levels), eps=1e-6, atol=1e-6)


def test_gradcheck_project_points(device):
    _, pts, cams, _ = make_inputs(1, 4, 2, 3, 1, 1, device, dtype=torch.float64, extent=6.0, seed=2)
    assert torch.autograd.gradcheck(lambda p: project_points(p, cams, IMG)[0], (pts,), eps=1e-6, atol=1e-5)


def test_flattened_layout_matches_level_list(device):
    levels, pts, cams, w = make_inputs(2, 30, 2, 3, 8, 4, device)
    flat, shapes = flatten_levels(levels)
    assert tuple(flat.shape) == (2, 3, sum(h * w for h, w in SHAPES), 8)
    back = unflatten_levels(flat, shapes)
    for a, b in zip(back, levels):
        assert torch.equal(a, b)
    out_list = sample_multiview(levels, pts, cams, IMG, w)
    out_flat = sample_multiview(flat, pts, cams, IMG, w, spatial_shapes=torch.tensor(shapes))
    out_dev = sample_multiview(flat, pts, cams, IMG, w, spatial_shapes=torch.tensor(shapes, device=device),
                               level_start_index=torch.tensor([0, 96, 120], device=device))
    # whole numbers held as floats are pixel counts all the same
    out_float = sample_multiview(flat, pts, cams, IMG, w, spatial_shapes=torch.tensor(shapes, dtype=torch.float32))
    assert_close(out_flat, out_list, rtol=1e-6, atol=1e-6)
    assert_close(out_dev, out_list, rtol=1e-6, atol=1e-6)
    assert torch.equal(out_float, out_flat)


def test_flat_features_with_strided_channels(device, monkeypatch):
    # flatten_levels lays a tap's channels side by side; a flat tensor whose channels are strided (a transposed
    # [B, N, C, S] view) is copied to that layout for the kernels, with the same output and gradients
    from stgs_kernels.sampling import custom_ops

    levels, pts, cams, w = make_inputs(2, 30, 2, 3, 8, 4, device, seed=31)
    flat, shapes = flatten_levels(levels)
    assert flat.is_contiguous()
    strided = flat.detach().transpose(-1, -2).contiguous().transpose(-1, -2).requires_grad_()
    assert strided.stride(-1) != 1 and torch.equal(strided, flat)
    seen = []
    real = custom_ops._sample_forward
    monkeypatch.setattr(custom_ops, "_sample_forward", lambda f, *a: seen.append(f.stride(-1)) or real(f, *a))
    go = torch.randn(2, 30, 8, generator=torch.Generator().manual_seed(2)).to(device)
    out = sample_multiview(strided, pts, cams, IMG, w, spatial_shapes=shapes)
    want = sample_multiview(flat, pts, cams, IMG, w, spatial_shapes=shapes)
    assert seen == [1, 1]
    assert_close(out, want, rtol=1e-6, atol=1e-6)
    g_strided, g_pts = torch.autograd.grad(out, [strided, pts], go)
    g_flat, g_pts_flat = torch.autograd.grad(want, [flat, pts], go)
    assert_close(g_strided, g_flat, rtol=1e-6, atol=1e-6, what="feature gradient")
    assert_close(g_pts, g_pts_flat, rtol=1e-6, atol=1e-6, what="point gradient")


def test_invisible_nan_behind_and_empty(device):
    levels, pts, cams, w = make_inputs(1, 6, 2, 4, 4, 2, device, seed=4)
    p = pts.detach().clone()
    p[0, 0, 0] = float("nan")
    p[0, 1, :, 2] = float("inf")
    p[0, 2] = 0.0  # at the cameras' ring centre below them: depth ~0 in every camera
    p[0, 2, :, 2] = 1.5
    p = p.requires_grad_()
    out = sample_multiview(levels, p, cams, IMG, w)
    assert torch.isfinite(out).all()
    _, visible = project_points(p, cams, IMG)
    assert not visible[0, 0, 0].any() and not visible[0, 1].any() and not visible[0, 2].any()
    assert torch.count_nonzero(out[0, 1]) == 0 and torch.count_nonzero(out[0, 2]) == 0
    go = torch.randn_like(out)
    gp, gw = torch.autograd.grad(out, [p, w], go)
    assert torch.isfinite(gp).all() and torch.isfinite(gw).all()
    assert torch.count_nonzero(gp[0, 0, 0]) == 0 and torch.count_nonzero(gw[0, 1]) == 0
    # NaN point -> the other point of the query still counts, as in the reference without it
    expected = ref.sample_multiview([t.detach() for t in levels], p.detach(), cams, IMG, w.detach())
    assert_close(out, expected, rtol=1e-4, atol=1e-5)
    # Q = 0
    empty = sample_multiview(levels, p[:, :0], cams, IMG, w[:, :0])
    assert tuple(empty.shape) == (1, 0, 4)
    pix, vis = project_points(p[:, :0], cams, IMG)
    assert tuple(pix.shape) == (1, 0, 2, 4, 2) and tuple(vis.shape) == (1, 0, 2, 4)


def test_points_near_image_borders(device):
    # points whose pixels sit 0.01 px inside and outside every border, on every level's edge taps
    B, N, C, G = 1, 2, 4, 1
    cams = surround_lidar2img(B, N, IMG).to(device=device, dtype=torch.float32)
    H, W = IMG
    inv = torch.linalg.inv(cams[0, 0].double().cpu())
    us = torch.tensor([0.01, -0.01, W - 0.01, W + 0.01, 0.5, W - 0.5, W / 2])
    vs = torch.tensor([0.01, H - 0.01, H + 0.01, -0.01, 0.5, H - 0.5, H / 2])
    uu, vv = torch.meshgrid(us, vs, indexing="ij")
    d = 5.0
    pix = torch.stack([uu.flatten() * d, vv.flatten() * d, torch.full_like(uu.flatten(), d),
                       torch.ones_like(uu.flatten())], -1).double()
    pts = (inv @ pix.T).T[:, :3].reshape(1, -1, 1, 3).to(device=device, dtype=torch.float32)
    Q = pts.shape[1]
    gen = torch.Generator().manual_seed(5)
    levels = [torch.randn(B, N, C, h, w, generator=gen).to(device) for h, w in SHAPES]
    w = torch.rand(B, Q, 1, N, len(SHAPES), G, generator=gen).to(device)
    out = sample_multiview(levels, pts, cams, IMG, w)
    expected = ref.sample_multiview([t.double().cpu() for t in levels], pts.double().cpu(), cams.double().cpu(),
                                    IMG, w.double().cpu())
    _, visible = project_points(pts, cams, IMG)
    assert visible[..., 0].any() and not visible[..., 0].all()
    assert_close(out, expected, rtol=1e-4, atol=1e-5, what="borders")


def test_poisoned_output_is_overwritten(device):
    # the forward kernel writes every output element itself (no reliance on zeroed memory)
    from stgs_kernels.sampling import op

    levels, pts, cams, w = make_inputs(1, 20, 2, 3, 8, 2, device, seed=6)
    original = torch.Tensor.new_empty

    def poisoned(self, *size, **kw):
        return original(self, *size, **kw).fill_(float("nan"))

    torch.Tensor.new_empty = poisoned
    try:
        out = sample_multiview(levels, pts, cams, IMG, w)
    finally:
        torch.Tensor.new_empty = original
    assert torch.isfinite(out).all()
    expected = ref.sample_multiview([t.detach() for t in levels], pts.detach(), cams, IMG, w.detach())
    assert_close(out, expected, rtol=1e-4, atol=1e-5)
    assert op is not None


@pytest.mark.parametrize("ordered", [False, True])
def test_poisoned_gradient_buffers_are_overwritten(monkeypatch, device, ordered, sample_plan_variant):
    # the backward kernel writes every element of the point and weight gradients itself (they are allocated
    # uninitialised): poison them, with invisible samples and NaN points among the inputs

    if ordered:
        sample_plan_variant(order_min_rows=1)
    levels, pts, cams, w = make_inputs(2, 30, 3, 4, 8, 2, device, seed=25)
    with torch.no_grad():
        pts[1, 2] = float("nan")
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(7)).to(out)
    original = torch.empty_like
    monkeypatch.setattr(torch, "empty_like", lambda t, **kw: original(t, **kw).fill_(float("nan")))
    gp, gw = torch.autograd.grad(out, [pts, w], go)
    monkeypatch.setattr(torch, "empty_like", original)
    assert torch.isfinite(gp).all() and torch.isfinite(gw).all()
    p64, w64 = pts.detach().double().cpu().requires_grad_(), w.detach().double().cpu().requires_grad_()
    exp = ref.sample_multiview([t.detach().double().cpu() for t in levels], p64, cams.double().cpu(), IMG, w64)
    egp, egw = torch.autograd.grad(exp, [p64, w64], go.double().cpu())
    egp[1, 2] = 0  # NaN points: zero gradient here, NaN in the reference
    assert_close(gp, egp, rtol=1e-3, atol=1e-4, what="points")
    assert_close(gw, egw, rtol=1e-3, atol=1e-4, what="weights")


def test_batches_are_independent(device):
    levels, pts, cams, w = make_inputs(3, 25, 2, 3, 8, 2, device, seed=7)
    out = sample_multiview(levels, pts, cams, IMG, w)
    for b in range(3):
        one = sample_multiview([t[b:b + 1] for t in levels], pts[b:b + 1], cams[b:b + 1], IMG, w[b:b + 1])
        assert_close(out[b:b + 1], one, rtol=1e-6, atol=1e-6)


def test_non_contiguous_and_half_inputs(device):
    levels, pts, cams, w = make_inputs(1, 30, 2, 3, 8, 2, device, seed=8)
    expected = sample_multiview(levels, pts, cams, IMG, w)
    nc_levels = [t.detach().transpose(-1, -2).contiguous().transpose(-1, -2) for t in levels]
    nc_pts = pts.detach().transpose(1, 2).contiguous().transpose(1, 2)
    assert not nc_pts.is_contiguous()
    out = sample_multiview(nc_levels, nc_pts, cams, IMG, w.detach())
    assert_close(out, expected, rtol=1e-6, atol=1e-6)
    half = sample_multiview([t.detach().half() for t in levels], pts.detach(), cams, IMG, w.detach().half())
    assert half.dtype == torch.float16  # the features' dtype (sums in float32, rounded once)
    assert_close(half, expected, rtol=1e-2, atol=2e-2)


def test_cpu_and_cuda_agree():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    levels, pts, cams, w = make_inputs(2, 500, 4, 6, 32, 4, "cpu", seed=9)
    out_cpu = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out_cpu.shape, generator=torch.Generator().manual_seed(1))
    g_cpu = torch.autograd.grad(out_cpu, [pts, w, *levels], go)
    cu = [[t.detach().cuda().requires_grad_() for t in levels], pts.detach().cuda().requires_grad_(), cams.cuda(),
          w.detach().cuda().requires_grad_()]
    out_cuda = sample_multiview(cu[0], cu[1], cu[2], IMG, cu[3])
    g_cuda = torch.autograd.grad(out_cuda, [cu[1], cu[3], *cu[0]], go.cuda())
    assert_close(out_cuda, out_cpu, rtol=1e-5, atol=1e-5)
    for a, e in zip(g_cuda, g_cpu):
        assert_close(a, e, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("mode", ["scatter", "gather"])
def test_cuda_graph_replay_matches_eager(monkeypatch, mode):
    # with check_cameras=False the op launches no host sync: forward and backward (rows in query_order, both
    # feature-gradient modes) captured once as a CUDA graph replay on refilled inputs to the eager results;
    # the camera check itself refuses to run inside a capture, with a message that says what to do
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")

    levels, pts, cams, w = make_inputs(1, 1500, 4, 6, 32, 4, "cuda", seed=36)
    inputs = [pts, w, *levels]
    go = torch.randn(1, 1500, 32, device="cuda")

    def step():
        out = sample_multiview(levels, pts, cams, IMG, w, check_cameras=False, feature_grad=mode)
        return (out, *torch.autograd.grad(out, inputs, go))

    replay, static = capture_cuda_graph(step)
    for seed in (37, 38):
        fresh = make_inputs(1, 1500, 4, 6, 32, 4, "cuda", seed=seed)
        with torch.no_grad():
            for t, new in zip(inputs, [fresh[1], fresh[3], *fresh[0]]):
                t.copy_(new)
        for t in static:
            t.fill_(float("nan"))
        replay()
        expected = step()
        names = ["out", "points", "weights"] + [f"features[{i}]" for i in range(len(levels))]
        for name, a, e in zip(names, static, expected):
            assert_close(a, e, rtol=1e-4, atol=1e-4, what=name)
    with pytest.raises(Exception) as info:
        with torch.cuda.graph(torch.cuda.CUDAGraph()):
            sample_multiview(levels, pts, cams, IMG, w, check_cameras=True)
    chain, e = [], info.value
    while e is not None:
        chain.append(str(e))
        e = e.__context__
    assert any("check_cameras=False" in m for m in chain), chain


def test_torch_compile_and_opcheck(device):
    levels, pts, cams, w = make_inputs(1, 10, 2, 3, 8, 2, device, seed=10)
    levels = [t.detach() for t in levels]

    def fn(p, weights):
        return sample_multiview(levels, p, cams, IMG, weights, check_cameras=False)

    compiled = torch.compile(fn, backend="aot_eager", fullgraph=True)
    assert_close(compiled(pts.detach(), w.detach()), fn(pts.detach(), w.detach()), rtol=1e-6, atol=1e-6)
    from stgs_kernels.sampling import op

    flat, shapes = flatten_levels(levels)
    table, start = op._level_table(shapes, flat.device)
    B, Q, P, N = 1, 10, 2, 3
    args = (flat.reshape(B * N, -1, 8), table, start, op.LOCATE_PROJECT, pts.detach().reshape(-1, 3),
            cams.reshape(N, 16), flat.new_empty(0, 2), w.detach().reshape(B * Q * P * N, -1),
            torch.randperm(B * Q).to(device=flat.device, dtype=torch.int32), Q, P, N, 2,
            [float(IMG[0]), float(IMG[1])], 1e-5)
    from stgs_kernels.sampling import plan_sample

    for feature_grad in ("scatter", "gather"):
        plan = plan_sample(device.type, feature_grad).args()
        torch.library.opcheck(torch.ops.stgs.sample_forward.default, (*args, plan))
    torch.library.opcheck(torch.ops.stgs.project_points.default,
                          (pts.detach().reshape(-1, 3), cams.reshape(N, 16), N, [32.0, 48.0], 1e-5))


def _nan_camera(cams):
    bad = cams.clone()
    bad[0, 1, 0, 0] = float("nan")
    return bad


def _singular_camera(cams):
    singular = cams.clone()
    singular[0, 2, 1, :3] = singular[0, 2, 0, :3]
    return singular


# one bad argument per case (the rest valid): the error type and the word its message must name
BAD_SAMPLING_INPUTS = {
    "points rank": (lambda lv, p, c, w: ((lv, p[0], c, IMG, w), {}), ValueError, "points"),
    "lidar2img rank": (lambda lv, p, c, w: ((lv, p, c[0], IMG, w), {}), ValueError, "lidar2img"),
    "camera count": (lambda lv, p, c, w: ((lv, p, c[:, :2], IMG, w), {}), ValueError, "features"),
    "weights levels": (lambda lv, p, c, w: ((lv, p, c, IMG, w[..., :1, :]), {}), ValueError, "weights"),
    "weights levels 2": (lambda lv, p, c, w: ((lv, p, c, IMG, w[..., :2, :]), {}), ValueError, "weights"),
    "groups": (lambda lv, p, c, w: ((lv, p, c, IMG, torch.rand(1, 4, 2, 3, 3, 3, device=p.device)), {}),
               ValueError, "groups"),
    "integer points": (lambda lv, p, c, w: ((lv, p.long(), c, IMG, w), {}), TypeError, "points"),
    "integer lidar2img": (lambda lv, p, c, w: ((lv, p, c.int(), IMG, w), {}), TypeError, "lidar2img"),
    "integer features": (lambda lv, p, c, w: (([t.int() for t in lv], p, c, IMG, w), {}), TypeError, "features"),
    "no level": (lambda lv, p, c, w: (([], p, c, IMG, w), {}), ValueError, "features"),
    "level cameras": (lambda lv, p, c, w: (([lv[0], lv[1][:, :2]], p, c, IMG, w[..., :2, :]), {}), ValueError,
                      "features"),
    "image_size zero": (lambda lv, p, c, w: ((lv, p, c, (0, 48), w), {}), ValueError, "image_size"),
    "image_size int": (lambda lv, p, c, w: ((lv, p, c, 32, w), {}), ValueError, "image_size"),
    "flat without shapes": (lambda lv, p, c, w: ((flatten_levels(lv)[0], p, c, IMG, w), {}), ValueError,
                            "spatial_shapes"),
    "flat wrong shapes": (lambda lv, p, c, w: ((flatten_levels(lv)[0], p, c, IMG, w),
                                               {"spatial_shapes": [[8, 12], [4, 6], [3, 4]]}), ValueError,
                          "spatial_shapes"),
    "level_start_index": (lambda lv, p, c, w: ((flatten_levels(lv)[0], p, c, IMG, w),
                                               {"spatial_shapes": torch.tensor(SHAPES),
                                                "level_start_index": torch.tensor([0, 90, 120])}),
                          ValueError, "level_start_index"),
    "fractional shapes": (lambda lv, p, c, w: ((flatten_levels(lv)[0], p, c, IMG, w),
                                               {"spatial_shapes": torch.tensor(SHAPES) + 0.5}), ValueError,
                          "whole numbers"),
    "non-finite shapes": (lambda lv, p, c, w: ((flatten_levels(lv)[0], p, c, IMG, w),
                                               {"spatial_shapes": [[float("nan"), 12], [4, 6]]}), ValueError,
                          "whole numbers"),
    # checked on either device when asked (the default checks on the CPU only: on CUDA it would wait for the GPU)
    "non-finite camera": (lambda lv, p, c, w: ((lv, p, _nan_camera(c), IMG, w), {"check_cameras": True}), ValueError,
                          "non-finite"),
    "singular camera": (lambda lv, p, c, w: ((lv, p, _singular_camera(c), IMG, w), {"check_cameras": True}),
                        ValueError, "singular"),
}


def _sampling_inputs(device):
    levels, pts, cams, w = make_inputs(1, 4, 2, 3, 8, 2, device, seed=11)
    return [t.detach() for t in levels], pts.detach(), cams, w.detach()


@pytest.mark.parametrize("case", list(BAD_SAMPLING_INPUTS))
def test_bad_input_raises_clear_errors(device, case):
    make, err, word = BAD_SAMPLING_INPUTS[case]
    args, kw = make(*_sampling_inputs(device))
    with pytest.raises(err, match=word):
        sample_multiview(*args, **kw)


def test_project_points_names_a_singular_camera(device):
    levels, pts, cams, w = _sampling_inputs(device)
    with pytest.raises(ValueError, match="singular"):
        project_points(pts, _singular_camera(cams), IMG, check_cameras=True)
    if device.type == "cpu":  # the default checks on the CPU
        with pytest.raises(ValueError, match="singular"):
            project_points(pts, _singular_camera(cams), IMG)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device")
@pytest.mark.parametrize("moved", ["weights", "lidar2img"])
def test_inputs_on_two_devices_are_named(device, moved):
    levels, pts, cams, w = _sampling_inputs(device)
    other = "cpu" if device.type == "cuda" else "cuda"
    if moved == "weights":
        w = w.to(other)
    else:
        cams = cams.to(other)
    with pytest.raises(ValueError, match=moved):
        sample_multiview(levels, pts, cams, IMG, w)


@pytest.mark.parametrize("B,Q,P,N,C,G,shapes,ordered", [
    (1, 1, 1, 1, 1, 1, [(5, 7)], False),
    (2, 60, 3, 4, 8, 2, SHAPES, False),
    (2, 60, 3, 4, 8, 2, SHAPES, True),
    (3, 17, 4, 2, 16, 16, [(6, 9), (1, 1)], False),
    (1, 40, 2, 3, 130, 2, SHAPES, True),
])
@pytest.mark.parametrize("mode", ["scatter", "gather"])
def test_feature_gradient_modes(monkeypatch, device, mode, B, Q, P, N, C, G, shapes, ordered, sample_plan_variant):
    # both ways of forming the feature gradient on every device ("auto" takes one per device): scattered with
    # float atomics, or summed per pixel from sorted tap entries; every element written (the buffer is
    # poisoned), NaN points and invisible samples among the inputs, rows in given and in spatial order; the
    # other gradients unchanged

    if ordered:
        sample_plan_variant(order_min_rows=1)
    levels, pts, cams, w = make_inputs(B, Q, P, N, C, G, device, shapes=shapes, seed=31)
    with torch.no_grad():
        pts[0, 0, 0] = float("nan")
    out = sample_multiview(levels, pts, cams, IMG, w, feature_grad=mode)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(8))
    original = torch.empty_like
    monkeypatch.setattr(torch, "empty_like", lambda t, **kw: original(t, **kw).fill_(float("nan")))
    grads = list(torch.autograd.grad(out, [pts, w, *levels], go.to(out)))
    monkeypatch.setattr(torch, "empty_like", original)
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp = ref.sample_multiview(l64, p64, c64, IMG, w64)
    exp_grads = list(torch.autograd.grad(exp, [p64, w64, *l64], go))
    grads[0][0, 0, 0] = exp_grads[0][0, 0, 0] = 0  # NaN point: zero gradient here, NaN in the reference
    names = ["points", "weights"] + [f"features[{i}]" for i in range(len(levels))]
    for name, a, e in zip(names, grads, exp_grads):
        assert torch.isfinite(a).all(), name
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=name)


@pytest.mark.parametrize("C,G", [(6, 6), (8, 2), (64, 2), (130, 2)])
def test_geometry_backward_lane_per_channel(monkeypatch, device, C, G, sample_plan_variant):
    # the geometry backward with a lane per channel of each group (groups of at most 32 channels on the GPU;
    # on the CPU's single lane only groups of one channel, forced on here) against the reference, and the
    # kernel each setting picks: every other case walks the lane's chunk of channels
    from stgs_kernels import _warp
    from stgs_kernels.sampling import backward_kernels
    if device.type == "cpu":  # the GPU's tiled kernels
        sample_plan_variant(lane_channels=C // G == 1, serial_backward=False)
    lane = C // G == 1 if device.type == "cpu" else C // G <= 32
    levels, pts, cams, w = make_inputs(2, 25, 3, 3, C, G, device, seed=41)
    used = []
    real = _warp.concrete_kernel
    monkeypatch.setattr(_warp, "concrete_kernel", lambda k, *a, **kw: used.append(k) or real(k, *a, **kw))
    out = sample_multiview(levels, pts, cams, IMG, w, feature_grad="gather")
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(10))
    grads = torch.autograd.grad(out, [pts, w], go.to(out))
    assert (backward_kernels.sample_geometry_lane_backward_kernel in used) == lane
    assert (backward_kernels.sample_geometry_backward_kernel in used) == (not lane)
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp = torch.autograd.grad(ref.sample_multiview(l64, p64, c64, IMG, w64), [p64, w64], go)
    for name, a, e in zip(["points", "weights"], grads, exp):
        assert e.abs().sum() > 0, name
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=name)


@pytest.mark.parametrize("chunk", [1, 3, 64, 100_000])
@pytest.mark.parametrize("C,shapes", [(130, [(1, 1), (3, 2)]), (6, [(6, 9), (1, 1)]), (136, [(1, 1), (3, 2)]),
                                      (8, [(6, 9), (1, 1)])])
def test_gathered_feature_gradient_chunks(monkeypatch, device, chunk, C, shapes, sample_plan_variant):
    # the gathered feature gradient walks the sorted taps in chunks: pixels whose run spans chunks (a 1x1 level
    # holds every visible sample's taps) are added into, the others stored; one slot per chunk, a chunk
    # boundary inside nearly every run, and one chunk for all taps must all give the reference's sums, in
    # every channel (130 = 4 * 33 - 2: the last thread holds two clamped channels); with C and C / G multiples
    # of 4 (136, 8) in the 4-vector kernel, on the CPU too
    from stgs_kernels import _warp
    from stgs_kernels.sampling import feature_grad_kernels

    sample_plan_variant(gather_chunk=chunk, vector_feature_grad=True)
    used = []
    real = _warp.concrete_kernel
    monkeypatch.setattr(_warp, "concrete_kernel", lambda k, *a, **kw: used.append(k) or real(k, *a, **kw))
    levels, pts, cams, w = make_inputs(2, 30, 3, 3, C, 2, device, shapes=shapes, seed=40)
    out = sample_multiview(levels, pts, cams, IMG, w, feature_grad="gather")
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    grads = torch.autograd.grad(out, levels, go.to(out))
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp = torch.autograd.grad(ref.sample_multiview(l64, p64, c64, IMG, w64), l64, go)
    assert exp[0].abs().sum() > 0
    for i, (a, e) in enumerate(zip(grads, exp)):
        assert_close(a, e, rtol=1e-4, atol=1e-4, what=f"features[{i}]")
    vector = feature_grad_kernels.feature_grad_gather_vector_kernel in used
    assert vector == (C % 4 == 0) and vector != (feature_grad_kernels.feature_grad_gather_kernel in used)


@pytest.mark.parametrize("mode", ["scatter", "gather", "vectors"])
def test_feature_gradient_modes_gradcheck(monkeypatch, device, mode, sample_plan_variant):
    # float64 gradcheck of each feature gradient; "vectors": the gathered one and the forward in the GPU's
    # 4-vector kernels (8 channels in 2 groups allow them), on the CPU too
    from stgs_kernels.compat.sparse4d import DeformableAggregationFunction as DAF
    from stgs_kernels.sampling import op

    if mode == "vectors":
        mode = "gather"
        sample_plan_variant(vector_feature_grad=True, block_forward=False, vector_forward=True)
    levels, pts, cams, w = make_inputs(1, 3, 2, 3, 8, 2, device, shapes=[(4, 6), (2, 3)], dtype=torch.float64,
                                       extent=6.0, seed=1)
    def fn(p, weights, l0, l1):
        return sample_multiview([l0, l1], p, cams, IMG, weights, feature_grad=mode)

    assert torch.autograd.gradcheck(fn, (pts, w, *levels), eps=1e-6, atol=1e-6)
    # given (normalised) locations, as Sparse4D's op takes them (weights over 2 levels, 2 groups)
    flat, shapes, start = DAF.feature_maps_format([t.detach() for t in levels])
    flat = flat.to(device).requires_grad_()
    gen = torch.Generator().manual_seed(3)
    loc = (torch.rand(1, 5, 3, 2, generator=gen, dtype=torch.float64) * 0.9 + 0.05).to(device).requires_grad_()
    wl = torch.rand(1, 5, 3, 2, 2, generator=gen, dtype=torch.float64).to(device).requires_grad_()
    def fn(f, l_, w_):
        return op.sample_locations(f, shapes, start, l_, w_, feature_grad=mode)

    assert torch.autograd.gradcheck(fn, (flat, loc, wl), eps=1e-6, atol=1e-5)


def test_feature_gradient_auto_picks_per_device_and_bad_setting_raises(monkeypatch, device):
    # "auto" (the default) gathers on CUDA and scatters on the CPU: seen from the kernels that run
    from stgs_kernels import _warp
    from stgs_kernels.sampling import backward_kernels, feature_grad_kernels

    assert inspect.signature(sample_multiview).parameters["feature_grad"].default == "auto"
    levels, pts, cams, w = make_inputs(1, 20, 2, 3, 8, 2, device, seed=35)
    used = []
    real = _warp.concrete_kernel
    monkeypatch.setattr(_warp, "concrete_kernel", lambda k, *a, **kw: used.append(k) or real(k, *a, **kw))
    torch.autograd.grad(sample_multiview(levels, pts, cams, IMG, w).sum(), levels)
    gathers = {feature_grad_kernels.feature_grad_gather_kernel, feature_grad_kernels.feature_grad_gather_vector_kernel}
    gathered = bool(gathers & set(used))
    assert gathered == (device.type == "cuda")
    scatter = (backward_kernels.sample_backward_serial_kernel if device.type == "cpu"
               else backward_kernels.sample_backward_kernel)
    assert (scatter in used) == (not gathered)
    with pytest.raises(ValueError, match="feature_grad must be one of"):
        torch.autograd.grad(sample_multiview(levels, pts, cams, IMG, w, feature_grad="fastest").sum(), levels)


@pytest.mark.parametrize("storage", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("gather", [False, True])
@pytest.mark.parametrize("layout", ["device", "gpu", "gpu_unsliced"])
@pytest.mark.parametrize("C,G", [(8, 2), (16, 2), (24, 1)])
def test_half_precision_features_read_in_place(monkeypatch, device, storage, gather, layout, C, G,
                                               sample_plan_variant):
    # float16 / bfloat16 features are read as stored (no float32 copy) and summed in float32: the result is the
    # reference's on the same (rounded) values, to float32 accuracy; their gradient comes back in their dtype.
    # layout "gpu": the CUDA forward layouts on either device (a thread per point adding its sums, or, unsliced,
    # one per query row storing them), groups of 8 channels (16, 2), (24, 1) read as 8-vectors (16 bytes)
    import warp as wp

    from stgs_kernels import _warp
    from stgs_kernels.sampling import kernels

    if layout != "device":
        if device.type != "cpu":
            pytest.skip("CUDA runs its own layouts as the device one")
        sample_plan_variant(block_forward=False, vector_forward=True, point_slices=0 if layout == "gpu" else 1,
                            serial_backward=False)
        monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    mode = "gather" if gather else "scatter"
    levels, pts, cams, w = make_inputs(2, 40, 3, 4, C, G, device, seed=33)
    half = [t.detach().to(storage).requires_grad_() for t in levels]
    used = []
    real = _warp.concrete_kernel
    monkeypatch.setattr(_warp, "concrete_kernel",
                        lambda k, dt, storage=None: used.append((k, storage)) or real(k, dt, storage))
    out = sample_multiview(half, pts, cams, IMG, w, feature_grad=mode)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    grads = torch.autograd.grad(out, [pts, w, *half], go.to(out))
    monkeypatch.setattr(_warp, "concrete_kernel", real)
    assert storage in [st for _, st in used]  # the half-precision instances ran
    eights = (layout != "device" or device.type == "cuda") and C // G % 8 == 0
    assert ((kernels.sample_forward_half_vector_kernel, storage) in used) == eights
    assert out.dtype == storage and all(g.dtype == storage for g in grads[2:])
    l64 = [t.detach().double().cpu().requires_grad_() for t in half]
    p64, w64 = pts.detach().double().cpu().requires_grad_(), w.detach().double().cpu().requires_grad_()
    exp = ref.sample_multiview(l64, p64, cams.double().cpu(), IMG, w64)
    u = 2.0 ** -11 if storage == torch.float16 else 2.0 ** -8  # the output is rounded once to the storage type
    assert_close(out, exp, rtol=u + 1e-4, atol=1e-5, what="forward")
    exp_grads = torch.autograd.grad(exp, [p64, w64, *l64], go.to(out.dtype).double())  # the same rounded gradient
    for name, a, e in zip(["points", "weights"], grads, exp_grads):
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=name)
    for i, (a, e) in enumerate(zip(grads[2:], exp_grads[2:])):  # rounded once to the storage type
        assert_close(a.double(), e, rtol=1e-2, atol=1e-2, what=f"features[{i}]")


def test_cameras_are_checked_on_every_call_whatever_wrote_them(device):
    """Nothing is remembered between calls: cameras written in place, through ``.data`` or through numpy after a
    call that passed are refused on the next call that checks (every CPU call, a CUDA call given
    ``check_cameras=True``); unchecked ones (``check_cameras=False``, or the CUDA default) only hide points."""
    levels, pts, cams, w = make_inputs(1, 10, 2, 3, 8, 2, device, seed=50)
    want = sample_multiview(levels, pts, cams, IMG, w)
    kept = cams[0, 1, 0, 0].item()
    cams.data[0, 1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        sample_multiview(levels, pts, cams, IMG, w, check_cameras=True)
    if device.type == "cpu":
        with pytest.raises(ValueError, match="non-finite"):
            sample_multiview(levels, pts, cams, IMG, w)
    else:
        assert torch.isfinite(sample_multiview(levels, pts, cams, IMG, w)).all()  # no read-back
    out = sample_multiview(levels, pts, cams, IMG, w, check_cameras=False)
    assert torch.isfinite(out).all()
    cams.data[0, 1, 0, 0] = kept
    assert torch.equal(sample_multiview(levels, pts, cams, IMG, w), want)
    if device.type == "cpu":
        same = cams.detach().clone()
        sample_multiview(levels, pts, same, IMG, w)
        same.numpy()[0, 1, 1, :3] = same.numpy()[0, 1, 0, :3]
        with pytest.raises(ValueError, match="singular"):
            project_points(pts, same, IMG)
    with torch.inference_mode():
        assert torch.isfinite(project_points(pts, cams.clone(), IMG)[0]).all()
