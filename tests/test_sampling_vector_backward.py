"""The sampling backward in the forward's vector layout (``SamplePlan.vector_backward``,
``stgs_kernels/sampling/vector_backward_kernels.py``): every gradient against the float64 reference, the lanes'
share of the runs, the kernel each shape takes, and the Sparse4D drop-in's given locations."""

import pytest
import torch

from stgs_kernels import sample_multiview
from stgs_kernels.sampling import reference as ref

from helpers import IMG, SHAPES, as_double_cpu, assert_close, make_inputs


def _kernels_used(monkeypatch):
    from stgs_kernels import _warp

    used = []
    real = _warp.concrete_kernel
    monkeypatch.setattr(_warp, "concrete_kernel", lambda k, *a, **kw: used.append(k) or real(k, *a, **kw))
    return used


def _vector_kernels():
    from stgs_kernels.sampling import vector_backward_kernels as k

    return {"scatter": (k.sample_vector_backward_kernel, k.sample_half_vector_backward_kernel),
            "geometry": (k.sample_vector_geometry_backward_kernel, k.sample_half_vector_geometry_backward_kernel)}


@pytest.mark.parametrize("lanes", [32, 1])
@pytest.mark.parametrize("runs", [1, 2, 4, 8, 16, 32, 40, 64, 96])
@pytest.mark.parametrize("groups", [1, 2, 3, 5, 8])
def test_lanes_take_every_run_once_in_aligned_segments(lanes, runs, groups):
    # lane_runs, run by a Warp kernel for every lane of a warp (the CUDA layout; 1: the CPU's): over the passes
    # of one level every (group, run) is taken by exactly one lane, the lanes of a group in a pass form an aligned
    # segment of seg lanes (what the xor shuffles of width seg sum over: seg a power of two, or the whole warp),
    # and one lane of each segment, the leader, writes the group's sum
    import warp as wp

    from stgs_kernels import _warp
    from stgs_kernels.sampling.vector_backward_kernels import lane_runs

    @wp.kernel
    def cover(lanes: int, runs: int, groups: int, taken: wp.array2d(dtype=wp.int32),
              group_of: wp.array2d(dtype=wp.int32), leaders: wp.array(dtype=wp.int32),
              seg_out: wp.array(dtype=wp.int32)):
        lane = wp.tid()
        seg, slot, run0, passes = lane_runs(lane, lanes, runs)
        seg_out[lane] = seg
        pass_index = int(0)
        for g0 in range(0, groups, passes):
            g = g0 + slot
            group_of[pass_index, lane] = g
            if g < groups:
                for k in range(run0, runs, seg):
                    wp.atomic_add(taken, g, k, 1)
                if run0 == 0:
                    wp.atomic_add(leaders, g, 1)
            pass_index += 1

    _warp.ensure_init()
    taken = wp.zeros((groups, runs), dtype=wp.int32, device="cpu")
    group_of = wp.full((groups, lanes), -1, dtype=wp.int32, device="cpu")
    leaders = wp.zeros(groups, dtype=wp.int32, device="cpu")
    seg_out = wp.zeros(lanes, dtype=wp.int32, device="cpu")
    wp.launch(cover, dim=lanes, inputs=[lanes, runs, groups, taken, group_of, leaders, seg_out], device="cpu")
    assert (taken.numpy() == 1).all()
    assert (leaders.numpy() == 1).all()
    seg = int(seg_out.numpy()[0])
    assert (seg_out.numpy() == seg).all() and lanes % seg == 0 and (seg & (seg - 1) == 0 or seg == lanes)
    for row in group_of.numpy():
        if (row < 0).all():
            continue
        segments = row.reshape(-1, seg)
        assert (segments == segments[:, :1]).all()  # one group per aligned segment


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("gather", [False, True])
@pytest.mark.parametrize("sliced", [True, False])
@pytest.mark.parametrize("C,G", [(8, 2), (16, 1), (64, 4), (128, 4), (256, 2), (512, 1)])
def test_vector_backward_matches_reference(monkeypatch, device, sample_plan_variant, dtype, gather, sliced, C, G):
    # every gradient of the vector backward against the float64 reference: groups of 1 to 128 runs of 4 channels
    # (fewer lanes than a warp a group, a whole warp, several runs a lane), the feature gradient by its vector
    # atomics or gathered, a row's points in blocks of their own or walked by one; a NaN point and points behind
    # or beside the cameras among the inputs; every geometry gradient's element written (the buffers are
    # poisoned). float64 to 1e-9 of the reference, so that a wrong or missing term cannot hide.
    sample_plan_variant(vector_backward=True, gather_feature_grad=gather, point_slices=0 if sliced else 1)
    levels, pts, cams, w = make_inputs(2, 30, 3, 4, C, G, device, dtype=dtype, seed=70 + C)
    with torch.no_grad():
        pts[0, 0, 0] = float("nan")
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(71))
    used = _kernels_used(monkeypatch)
    original = torch.empty_like
    monkeypatch.setattr(torch, "empty_like", lambda t, **kw: original(t, **kw).fill_(float("nan")))
    grads = list(torch.autograd.grad(out, [pts, w, *levels], go.to(out)))
    monkeypatch.undo()
    want = _vector_kernels()["geometry" if gather else "scatter"][0]
    assert want in used
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp = ref.sample_multiview(l64, p64, c64, IMG, w64)
    exp_grads = list(torch.autograd.grad(exp, [p64, w64, *l64], go))
    grads[0][0, 0, 0] = exp_grads[0][0, 0, 0] = 0  # the NaN point: zero gradient here, NaN in the reference
    tol = dict(rtol=1e-9, atol=1e-11) if dtype == torch.float64 else dict(rtol=1e-3, atol=1e-4)
    for name, a, e in zip(["points", "weights"] + [f"features[{i}]" for i in range(len(levels))], grads, exp_grads):
        assert torch.isfinite(a).all(), name
        assert e.abs().sum() > 0, name
        assert_close(a, e, **tol, what=name)


@pytest.mark.parametrize("storage", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("gather", [False, True])
@pytest.mark.parametrize("C,G", [(16, 2), (64, 1), (128, 4)])
def test_vector_backward_reads_half_features_as_8_vectors(monkeypatch, device, sample_plan_variant, storage, gather,
                                                          C, G):
    # float16 / bfloat16 features read 8 channels a vector and summed in float32: the gradients are the reference's
    # on the same rounded features, the features' own rounded once to their dtype
    sample_plan_variant(vector_backward=True, gather_feature_grad=gather)
    levels, pts, cams, w = make_inputs(2, 40, 3, 4, C, G, device, seed=72)
    half = [t.detach().to(storage).requires_grad_() for t in levels]
    out = sample_multiview(half, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(73))
    used = _kernels_used(monkeypatch)
    grads = torch.autograd.grad(out, [pts, w, *half], go.to(out))
    monkeypatch.undo()
    assert _vector_kernels()["geometry" if gather else "scatter"][1] in used
    assert all(g.dtype == storage for g in grads[2:])
    l64 = [t.detach().double().cpu().requires_grad_() for t in half]
    p64, w64 = pts.detach().double().cpu().requires_grad_(), w.detach().double().cpu().requires_grad_()
    exp = ref.sample_multiview(l64, p64, cams.double().cpu(), IMG, w64)
    exp_grads = torch.autograd.grad(exp, [p64, w64, *l64], go.to(out.dtype).double())
    for name, a, e in zip(["points", "weights"], grads, exp_grads):
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=name)
    for i, (a, e) in enumerate(zip(grads[2:], exp_grads[2:])):
        assert_close(a.double(), e, rtol=1e-2, atol=1e-2, what=f"features[{i}]")


@pytest.mark.parametrize("C,G,vector", [(24, 2, False), (12, 1, False), (6, 3, False), (40, 5, True), (384, 3, True)])
def test_vector_backward_takes_the_shapes_it_can(monkeypatch, device, sample_plan_variant, C, G, vector):
    # groups whose runs of 4 channels are not a power of two below 32 (3, 3 and half a run) take the other
    # kernels, with the same gradients; 2 runs (40 channels in 5 groups) and 32 (384 in 3) take the vector one
    sample_plan_variant(vector_backward=True)
    levels, pts, cams, w = make_inputs(1, 20, 2, 3, C, G, device, seed=74)
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(75))
    used = _kernels_used(monkeypatch)
    grads = torch.autograd.grad(out, [pts, w, *levels], go.to(out))
    monkeypatch.undo()
    assert any(k in used for ks in _vector_kernels().values() for k in ks) == vector
    l64, p64, c64, w64 = as_double_cpu(levels, pts, cams, w)
    exp_grads = torch.autograd.grad(ref.sample_multiview(l64, p64, c64, IMG, w64), [p64, w64, *l64], go)
    for i, (a, e) in enumerate(zip(grads, exp_grads)):
        assert_close(a, e, rtol=1e-3, atol=1e-4, what=f"grad {i}")


@pytest.mark.parametrize("which", ["features", "geometry"])
def test_vector_backward_computes_only_what_is_asked(monkeypatch, device, sample_plan_variant, which):
    # features without gradient take the geometry-only kernel; weights and points without gradient, the feature
    # gradient alone (by the kernel's atomics); either way the same values as both together
    sample_plan_variant(vector_backward=True, gather_feature_grad=False)
    levels, pts, cams, w = make_inputs(2, 20, 3, 4, 32, 2, device, seed=76)
    out = sample_multiview(levels, pts, cams, IMG, w)
    go = torch.randn(out.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(77)).to(out)
    both = torch.autograd.grad(out, [pts, w, *levels], go)
    if which == "features":
        out = sample_multiview(levels, pts.detach(), cams, IMG, w.detach())
        got, want = torch.autograd.grad(out, levels, go), both[2:]
    else:
        used = _kernels_used(monkeypatch)
        out = sample_multiview([t.detach() for t in levels], pts, cams, IMG, w)
        got, want = torch.autograd.grad(out, [pts, w], go), both[:2]
        monkeypatch.undo()
        assert _vector_kernels()["geometry"][0] in used
    for a, e in zip(got, want):
        torch.testing.assert_close(a, e, rtol=1e-5, atol=1e-6)


def test_vector_backward_of_given_locations_matches_the_default(device, sample_plan_variant):
    # the Sparse4D drop-in's given locations (their gradient written by the kernel, no projection): the vector
    # backward gives the gradients of the default plan's kernels, features, locations and weights
    from stgs_kernels.compat.sparse4d import DeformableAggregationFunction
    from stgs_kernels.testing import random_levels

    gen = torch.Generator().manual_seed(78)
    levels = [t.to(device) for t in random_levels(2, 3, 64, SHAPES, generator=gen)]
    flat, table, start = DeformableAggregationFunction.feature_maps_format(levels)
    P = 50 * 13  # 50 anchors of 13 points
    loc = (torch.rand(2, P, 3, 2, generator=gen) * 1.2 - 0.1).to(device)  # some outside (0, 1)
    wd = torch.rand(2, P, 3, len(SHAPES), 8, generator=gen).to(device)
    args = [flat, table, start, loc, wd]

    def grads():
        ins = [a.detach().requires_grad_() if a.is_floating_point() else a for a in args]
        out = DeformableAggregationFunction.apply(*ins)
        go = torch.randn(out.shape, generator=torch.Generator().manual_seed(79)).to(out)
        return torch.autograd.grad(out, [ins[0], ins[3], ins[4]], go)

    want = grads()
    sample_plan_variant(vector_backward=True, gather_feature_grad=False)
    got = grads()
    for name, a, e in zip(["features", "locations", "weights"], got, want):
        assert e.abs().sum() > 0, name
        torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-5, msg=name)


def test_vector_backward_gradcheck_float64(device, sample_plan_variant):
    sample_plan_variant(vector_backward=True, gather_feature_grad=False)
    levels, pts, cams, w = make_inputs(1, 3, 2, 2, 8, 2, device, shapes=[(5, 7), (3, 4)], dtype=torch.float64,
                                       seed=80, extent=6.0)
    assert torch.autograd.gradcheck(lambda p, ww, *lv: sample_multiview(list(lv), p, cams, IMG, ww),
                                    (pts, w, *levels), eps=1e-6, atol=1e-7, nondet_tol=1e-12)


def test_vector_backward_leaves_launches_past_int32_to_the_other_kernels():
    # a warp per query row: a launch of 2^31 threads or more would wrap wp.tid(), so such calls take the tiled
    # kernels (which take a block per row) instead
    from stgs_kernels.sampling import custom_ops
    from stgs_kernels.sampling.plan import override_sample_plan, plan_sample

    feats = torch.zeros(1, 4, 64)
    with override_sample_plan(vector_backward=True):
        plan = plan_sample("cuda")
    k = custom_ops._vector_backward(plan, feats, 64, 32, True, 2 ** 31 - 1)
    assert k is not None
    assert custom_ops._vector_backward(plan, feats, 64, 32, True, 2 ** 31) is None
    assert custom_ops._vector_backward(plan_sample("cuda"), feats, 64, 32, True, 32) is None  # off by default

