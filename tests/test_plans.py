"""The op families' plans: decided from sizes, device and options alone, once per key; variants chosen by a plan
or by an override block, never by patching a function."""

import dataclasses
import threading

import pytest
import torch

from stgs_kernels import GridSpec, splat_gaussians
from stgs_kernels.splat import SplatPlan, override_plan, plan_splat
from stgs_kernels.splat import custom_ops as ops
from stgs_kernels.splat import plan as P

from helpers import as_tuple, assert_close, random_gaussians

GRID = GridSpec(origin=(-2.0, -2.0, -1.0), voxel_size=0.5, shape=(8, 8, 4))


def test_each_device_gets_its_own_choices():
    cpu = plan_splat(2, 100, 18, GRID, True, "cpu")
    cuda = plan_splat(2, 100, 18, GRID, True, "cuda")
    assert (cpu.chunk_size, cuda.chunk_size) == (P.CHUNK_CPU, P.CHUNK_CUDA)
    assert (cpu.scatter_groups, cuda.scatter_groups) == (1, 20)  # one per summed channel on CUDA (C + 2)
    assert (cpu.fused_feature_grad, cuda.fused_feature_grad) == (True, False)
    assert (cpu.backward_inputs_in_kernel, cuda.backward_inputs_in_kernel) == (False, True)
    assert (cpu.row_channels, cuda.row_channels) == (0, 1)
    assert cpu.wide_backward and cuda.wide_backward
    assert cuda.tile == P.GATHER_TILE and cuda.max_tiles == P.gather_max_tiles("cuda", 200)
    assert plan_splat(2, 100, 18, GRID, True, "cuda", algorithm="scatter").tile == 0
    assert plan_splat(2, 100, 18, GRID, True, "cuda", chunk_size=7).chunk_size == 7


def test_a_plan_is_made_once_per_key_and_only_from_it():
    a = plan_splat(1, 30, 4, GRID, False, "cpu")
    assert plan_splat(1, 30, 4, GRID, False, "cpu") is a
    assert plan_splat(1, 31, 4, GRID, False, "cuda") is not a
    # the public call takes it from the sizes: two calls on other values of the same shapes share one plan
    seen = []
    real = ops._splat_gaussians_grid
    for seed in (1, 2):
        ins = [t.detach() for t in random_gaussians(1, 30, 4, GRID, "cpu", seed=seed)]
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(ops, "_splat_gaussians_grid", lambda *args: seen.append(args[-2]) or real(*args))
            splat_gaussians(*ins, GRID)
    assert seen[0] == seen[1] == a.args()


def test_args_round_trip_and_bad_fields_are_refused():
    plan = plan_splat(2, 10, 3, GRID, True, "cuda")
    assert SplatPlan.from_args(plan.args()) == plan
    assert SplatPlan.from_args(list(plan.args())) == plan
    for field, value in [("chunk_size", 0), ("chunk_size", 2 ** 21), ("tile", 3), ("scatter_groups", 33),
                         ("scatter_groups", 0), ("row_channels", -1), ("wide_backward", 1), ("chunk_size", True),
                         ("max_tiles", 0)]:
        with pytest.raises(ValueError, match=field):
            dataclasses.replace(plan, **{field: value})


def test_override_plan_nests_restores_and_stays_on_its_thread():
    base = plan_splat(1, 20, 4, GRID, False, "cuda")
    with override_plan(wide_backward=False):
        assert plan_splat(1, 20, 4, GRID, False, "cuda") == dataclasses.replace(base, wide_backward=False)
        with override_plan(chunk_size=9):
            assert plan_splat(1, 20, 4, GRID, False, "cuda") == dataclasses.replace(base, wide_backward=False,
                                                                                  chunk_size=9)
        other = []
        thread = threading.Thread(target=lambda: other.append(plan_splat(1, 20, 4, GRID, False, "cuda")))
        thread.start()
        thread.join()
        assert other == [base]
        assert plan_splat(1, 20, 4, GRID, False, "cuda").chunk_size == base.chunk_size
    assert plan_splat(1, 20, 4, GRID, False, "cuda") is base
    with pytest.raises(ValueError, match="unknown SplatPlan fields"):
        with override_plan(fast=True):
            pass


@pytest.mark.parametrize("mode", ["additive", "probabilistic"])
def test_a_given_plan_runs_the_call(device, mode, monkeypatch):
    """``plan=`` runs the call as the plan says (here: scatter instead of the default gather, the two-pass
    backward), with the default's outputs and gradients up to summation order; a plan of another type, or one
    beside ``chunk_size`` / ``algorithm``, is refused."""
    ins = random_gaussians(2, 40, 5, GRID, device, seed=3)
    default = plan_splat(2, 40, 5, GRID, mode == "probabilistic", device.type, algorithm="gather")
    variant = dataclasses.replace(default, tile=0, max_tiles=0, wide_backward=False, chunk_size=5)
    gathered = []
    real = ops._gather
    monkeypatch.setattr(ops, "_gather", lambda *a: gathered.append(1) or real(*a))
    want = as_tuple(splat_gaussians(*ins, GRID, mode=mode, plan=default))
    assert gathered == [1]
    got = as_tuple(splat_gaussians(*ins, GRID, mode=mode, plan=variant))
    assert gathered == [1]  # the variant scatters
    assert_close(got, tuple(w.detach() for w in want), rtol=1e-5, atol=1e-6, what=mode)
    g_want = torch.autograd.grad(sum(w.square().sum() for w in want), ins)
    g_got = torch.autograd.grad(sum(w.square().sum() for w in got), ins)
    for name, g, w in zip(["means", "scales", "rotations", "opacities", "features"], g_got, g_want):
        assert_close(g, w, rtol=1e-4, atol=1e-5 * w.abs().max().item(), what=name)
    with pytest.raises(TypeError, match="SplatPlan"):
        splat_gaussians(*ins, GRID, mode=mode, plan=default.args())
    with pytest.raises(ValueError, match="from the plan"):
        splat_gaussians(*ins, GRID, mode=mode, plan=default, chunk_size=8)


def test_conv_plans_per_device_and_a_given_plan_runs_the_call(device):
    from stgs_kernels import gaussian_neighbours, submanifold_conv3d
    from stgs_kernels.sparse_conv import ConvPlan, override_conv_plan, plan_conv
    from stgs_kernels.sparse_conv import plan as CP

    cpu, cuda = plan_conv("cpu"), plan_conv("cuda")
    assert (cpu.algorithm, cuda.algorithm) == (CP.PER_OFFSET, CP.GEMM)
    assert (cpu.whole_rows, cuda.whole_rows, cpu.row_products, cuda.row_products) == (True, False, False, True)
    assert plan_conv("cuda", "implicit").algorithm == CP.IMPLICIT and plan_conv("cpu") is cpu
    assert ConvPlan.from_args(cuda.args()) == cuda
    with pytest.raises(ValueError, match="algorithm"):
        plan_conv("cpu", "fast")
    with pytest.raises(ValueError, match="blocks_per_sm"):
        dataclasses.replace(cuda, blocks_per_sm=0)
    with override_conv_plan(whole_rows=False):
        assert plan_conv("cpu") == dataclasses.replace(cpu, whole_rows=False)
    assert plan_conv("cpu") is cpu
    gen = torch.Generator().manual_seed(4)
    m = (torch.rand(1, 80, 3, generator=gen) * 3.8 - 1.9).to(device)
    f = torch.randn(1, 80, 4, generator=gen).to(device)
    w = torch.randn(27, 4, 6, generator=gen).to(device)
    nb = gaussian_neighbours(m, 0.5, (-2, -2, -2, 2, 2, 2), 3)
    want = submanifold_conv3d(f, nb, w)
    for algorithm in CP.ALGORITHMS:
        for whole_rows in (False, True) if device.type == "cpu" else (False,):
            plan = dataclasses.replace(plan_conv(device.type, algorithm), whole_rows=whole_rows)
            assert_close(submanifold_conv3d(f, nb, w, plan=plan), want, rtol=1e-5, atol=1e-5, what=algorithm)
    if device.type == "cuda":
        with pytest.raises(ValueError, match="whole_rows"):
            submanifold_conv3d(f, nb, w, plan=dataclasses.replace(cuda, whole_rows=True))
    with pytest.raises(TypeError, match="ConvPlan"):
        submanifold_conv3d(f, nb, w, plan=cpu.args())
    with pytest.raises(ValueError, match="from the plan"):
        submanifold_conv3d(f, nb, w, plan=cpu, algorithm="implicit")


def test_sample_plans_per_device_and_a_given_plan_runs_the_call(device):
    from stgs_kernels import sample_multiview
    from stgs_kernels.sampling import SamplePlan, override_sample_plan, plan_sample
    from stgs_kernels.testing import random_levels, random_points, surround_lidar2img

    cpu, cuda = plan_sample("cpu"), plan_sample("cuda")
    fields = ("block_forward", "point_slices", "serial_backward", "gather_feature_grad")
    assert [getattr(cpu, f) for f in fields] == [True, 1, True, False]
    assert [getattr(cuda, f) for f in fields] == [False, 0, False, True]
    assert plan_sample("cpu", "gather").gather_feature_grad and not plan_sample("cuda", "scatter").gather_feature_grad
    assert SamplePlan.from_args(cuda.args()) == cuda and plan_sample("cpu") is cpu
    with pytest.raises(ValueError, match="feature_grad"):
        plan_sample("cpu", "fast")
    with override_sample_plan(order_min_rows=1):
        assert plan_sample("cpu") == dataclasses.replace(cpu, order_min_rows=1)
    assert plan_sample("cpu") is cpu
    gen = torch.Generator().manual_seed(6)
    levels = [t.float().to(device) for t in random_levels(1, 2, 8, [(8, 12), (4, 6)], generator=gen)]
    pts = random_points(1, 40, 3, extent=6.0, generator=gen).float().to(device)
    cams = surround_lidar2img(1, 2, (32, 48)).float().to(device)
    w = torch.rand(1, 40, 3, 2, 2, 2, generator=gen).to(device)
    want = sample_multiview(levels, pts, cams, (32, 48), w)
    variant = dataclasses.replace(plan_sample(device.type), order_min_rows=1, gather_feature_grad=True)
    assert_close(sample_multiview(levels, pts, cams, (32, 48), w, plan=variant), want, rtol=1e-5, atol=1e-6)
    with pytest.raises(TypeError, match="SamplePlan"):
        sample_multiview(levels, pts, cams, (32, 48), w, plan=cpu.args())
    with pytest.raises(ValueError, match="from the plan"):
        sample_multiview(levels, pts, cams, (32, 48), w, plan=cpu, feature_grad="gather")
