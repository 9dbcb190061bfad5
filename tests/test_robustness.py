"""What a user gets at the edges: ops called from several threads, empty and degenerate sizes, and float32
at extreme scales. Each case is its own test; every op is compared with a serial call or a reference."""

import threading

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
from stgs_kernels.compat.gaussianformer import LocalAggregator, ProbLocalAggregator
from stgs_kernels.compat.sparse4d import deformable_aggregation
from stgs_kernels.testing import surround_lidar2img

IMAGE = (48, 64)
LEVELS = [(12, 16), (6, 8)]


def _sampling_inputs(B=1, N=2, C=8, Q=40, P=3, levels=LEVELS, G=2, seed=0, device="cpu"):
    gen = torch.Generator().manual_seed(seed)
    feats = [torch.randn(B, N, C, h, w, generator=gen).to(device).requires_grad_() for h, w in levels]
    points = (torch.randn(B, Q, P, 3, generator=gen) * 4).to(device).requires_grad_()
    weights = torch.rand(B, Q, P, N, len(levels), G, generator=gen).to(device).requires_grad_()
    cams = surround_lidar2img(B, N, IMAGE, dtype=torch.float32).to(device)
    return feats, points, cams, weights


def _sample_and_grads(seed, device="cpu", **kw):
    feats, points, cams, weights = _sampling_inputs(seed=seed, device=device, **kw)
    out = sample_multiview(feats, points, cams, IMAGE, weights)
    out.square().sum().backward()
    return [out.detach(), points.grad, weights.grad] + [f.grad for f in feats]


def _conv_and_grads(seed, algorithm, nb):
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(1, nb.num_gaussians, 16, generator=gen).requires_grad_()
    w = torch.randn(27, 16, 16, generator=gen).requires_grad_()
    out = submanifold_conv3d(x, nb, w, algorithm=algorithm)
    out.square().sum().backward()
    return [out.detach(), x.grad, w.grad]


def _splat_and_grads(seed):
    grid = GridSpec.from_pc_range([-4, -4, -2, 4, 4, 2], 0.5)
    gen = torch.Generator().manual_seed(seed)
    m = (torch.rand(1, 30, 3, generator=gen) * 8 - 4).requires_grad_()
    s = (torch.rand(1, 30, 3, generator=gen) * 0.5 + 0.2).requires_grad_()
    r = torch.randn(1, 30, 4, generator=gen).requires_grad_()
    o = torch.rand(1, 30, generator=gen).requires_grad_()
    f = torch.randn(1, 30, 5, generator=gen).requires_grad_()
    occ, sem = splat_gaussians(m, s, r, o, f, grid, mode="probabilistic")
    (occ.sum() + sem.square().sum()).backward()
    return [occ.detach(), sem.detach(), m.grad, s.grad, r.grad, o.grad, f.grad]


def _concurrently(fn, jobs: int = 6, repeats: int = 3) -> list:
    """``fn(i)`` for i < jobs, each in its own thread ``repeats`` times at once; the last results."""
    results, errors = [None] * jobs, []
    barrier = threading.Barrier(jobs)

    def work(i):
        try:
            barrier.wait()
            for _ in range(repeats):
                results[i] = fn(i)
        except Exception as e:  # reported below: a thread's exception would otherwise vanish
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(jobs)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    return results


@pytest.mark.parametrize("op", ["sampling", "conv_gemm", "conv_implicit", "splat"])
def test_threads_give_the_serial_results_bit_for_bit(op):
    # Warp's CPU tile arena is one static per module: unserialised, concurrent tiled kernels (the sampling
    # backward, the GEMM convolution) crash the interpreter
    if op == "sampling":
        fn = lambda i: _sample_and_grads(i)  # noqa: E731
    elif op == "splat":
        fn = _splat_and_grads
    else:
        means = torch.rand(1, 300, 3, generator=torch.Generator().manual_seed(5)) * 16 - 8
        nb = gaussian_neighbours(means, 1.0, [-8, -8, -8, 8, 8, 8], 3)
        algorithm = op.split("_")[1]
        fn = lambda i: _conv_and_grads(i, algorithm, nb)  # noqa: E731
    serial = [fn(i) for i in range(6)]
    for got, want in zip(_concurrently(fn), serial):
        for a, b in zip(got, want):
            assert torch.equal(a, b)


# ----------------------------------------------------------------------------------------------------
# empty and degenerate sizes: the right shape (zeros where a sum runs over nothing), gradients included


@pytest.mark.parametrize("case,kw,shape", [
    ("B = 0", dict(B=0), (0, 40, 8)),
    ("Q = 0", dict(Q=0), (1, 0, 8)),
    ("P = 0", dict(P=0), (1, 40, 8)),
    ("C = 0", dict(C=0, G=1), (1, 40, 0)),
])
def test_sample_multiview_empty_sizes(device, case, kw, shape):
    feats, points, cams, weights = _sampling_inputs(device=device, **kw)
    out = sample_multiview(feats, points, cams, IMAGE, weights)
    assert tuple(out.shape) == shape and (out == 0).all()
    out.sum().backward()
    for t in [points, weights] + feats:
        assert t.grad is not None and tuple(t.grad.shape) == tuple(t.shape) and (t.grad == 0).all()


@pytest.mark.parametrize("level", [(0, 8), (6, 0)])
def test_sample_multiview_rejects_an_empty_level(level):
    feats, points, cams, weights = _sampling_inputs(levels=[level, (3, 4)])
    with pytest.raises(ValueError, match=r"features\[0\] has an empty level"):
        sample_multiview(feats, points, cams, IMAGE, weights)


def test_sample_multiview_rejects_no_camera():
    feats, points, cams, weights = _sampling_inputs(N=0)
    with pytest.raises(ValueError, match="lidar2img must hold at least one camera"):
        sample_multiview(feats, points, cams, IMAGE, weights)


@pytest.mark.parametrize("eps", [-1.0, float("nan"), float("inf"), "0.1"])
def test_depth_eps_must_be_finite_and_not_negative(eps):
    feats, points, cams, weights = _sampling_inputs()
    with pytest.raises(ValueError, match="depth_eps"):
        sample_multiview(feats, points, cams, IMAGE, weights, depth_eps=eps)
    with pytest.raises(ValueError, match="depth_eps"):
        project_points(points, cams, IMAGE, depth_eps=eps)


@pytest.mark.parametrize("kw,shape", [(dict(B=0), (0, 40, 3, 2, 2)), (dict(P=0), (1, 40, 0, 2, 2))])
def test_project_points_empty_sizes(kw, shape):
    _, points, cams, _ = _sampling_inputs(**kw)
    pixels, visible = project_points(points, cams, IMAGE)
    assert tuple(pixels.shape) == shape and tuple(visible.shape) == shape[:-1]


@pytest.mark.parametrize("kw,shape", [(dict(B=0), (0, 5, 8)), (dict(P=0), (1, 0, 8)), (dict(N=0), (1, 5, 8)),
                                      (dict(C=0, G=1), (1, 5, 0))])
def test_deformable_aggregation_empty_sizes(device, kw, shape):
    B, P, N, C, G = (kw.get(k, d) for k, d in (("B", 1), ("P", 5), ("N", 2), ("C", 8), ("G", 2)))
    feats = torch.randn(B, N, 30, C, device=device, requires_grad=True)
    locs = torch.rand(B, P, N, 2, device=device, requires_grad=True)
    weights = torch.rand(B, P, N, 2, G, device=device, requires_grad=True)
    out = deformable_aggregation(feats, torch.tensor([[4, 6], [2, 3]]), torch.tensor([0, 24]), locs, weights)
    assert tuple(out.shape) == shape and (out == 0).all()
    out.sum().backward()
    assert all(t.grad is not None and (t.grad == 0).all() for t in (feats, locs, weights))


@pytest.mark.parametrize("algorithm", ["per_offset", "implicit", "gemm"])
@pytest.mark.parametrize("case,B,K,C_in,C_out", [("K = 0", 1, 0, 4, 5), ("B = 0", 0, 20, 4, 5),
                                                  ("C_in = 0", 1, 20, 0, 5), ("C_out = 0", 1, 20, 4, 0)])
def test_submanifold_conv_empty_sizes(algorithm, case, B, K, C_in, C_out):
    means = torch.rand(B, K, 3, generator=torch.Generator().manual_seed(1)) * 6 - 3
    nb = gaussian_neighbours(means, 1.0, [-4, -4, -4, 4, 4, 4], 3)
    x = torch.randn(B, K, C_in, requires_grad=True)
    w = torch.randn(27, C_in, C_out, requires_grad=True)
    bias = torch.randn(C_out, requires_grad=True)
    out = submanifold_conv3d(x, nb, w, bias, algorithm=algorithm)
    assert tuple(out.shape) == (B, K, C_out)
    # with no input channel a convolution is its bias, at every Gaussian inside the grid
    expected = (nb.slot >= 0).reshape(B, K, 1).float() * bias if C_in == 0 else torch.zeros(B, K, C_out)
    torch.testing.assert_close(out, expected)
    out.sum().backward()
    assert (x.grad == 0).all() and (w.grad == 0).all() and tuple(w.grad.shape) == tuple(w.shape)


@pytest.mark.parametrize("agg", [LocalAggregator, ProbLocalAggregator])
@pytest.mark.parametrize("name,shape", [("cov3D", (1, 6, 3, 2)), ("scales", (1, 6, 2)), ("means3D", (1, 6, 2))])
def test_gaussianformer_adapters_name_a_misshapen_argument(agg, name, shape):
    grid = GridSpec.from_pc_range([-4, -4, -2, 4, 4, 2], 1.0)
    args = dict(pts=grid.centers().reshape(1, -1, 3), means3D=torch.randn(1, 6, 3), opacities=torch.rand(1, 6),
                semantics=torch.randn(1, 6, 4), scales=torch.rand(1, 6, 3) + 0.3,
                cov3D=torch.eye(3).expand(1, 6, 3, 3).clone())
    args[name] = torch.ones(shape)
    with pytest.raises(ValueError, match=name):
        agg(3.0, 8, 8, 4, [-4, -4, -2], 1.0)(*args.values())


# ----------------------------------------------------------------------------------------------------
# float32 at extreme scales


@pytest.mark.parametrize("scale", [1e3, 1e8, 1e20])
def test_huge_gaussians_cover_the_grid_in_float32(scale):
    # the support test once divided by a determinant that underflows float32 (1e-48 at 1e8 m): the Gaussian
    # vanished silently; scales above MAX_SCALE are clamped to it
    grid = GridSpec.from_pc_range([-4, -4, -2, 4, 4, 2], 1.0)
    for dt in (torch.float32, torch.float64):
        m, r = torch.zeros(1, 1, 3, dtype=dt), torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], dtype=dt)
        out = splat_gaussians(m, torch.full((1, 1, 3), scale, dtype=dt), r, torch.ones(1, 1, dtype=dt),
                              torch.ones(1, 1, 1, dtype=dt), grid)
        assert out.min() > 0.9999 and out.max() <= 1.0


def test_huge_gaussian_given_by_its_inverse_covariance():
    grid = GridSpec.from_pc_range([-4, -4, -2, 4, 4, 2], 1.0)
    inv = torch.eye(3).expand(1, 1, 3, 3) * 1e-16  # scales of 1e8 m
    out = splat_gaussians_cov(torch.zeros(1, 1, 3), inv, torch.ones(1, 1), torch.ones(1, 1, 1), grid)
    assert out.min() > 0.9999


def test_nan_max_scales_drop_the_gaussian():
    grid = GridSpec.from_pc_range([-4, -4, -2, 4, 4, 2], 1.0)
    means = torch.zeros(1, 2, 3)
    inv = torch.eye(3).expand(1, 2, 3, 3)
    feats = torch.ones(1, 2, 1, requires_grad=True)
    out = splat_gaussians_cov(means, inv, torch.ones(1, 2), feats, grid, support="cube",
                              max_scales=torch.tensor([[float("nan"), 1.0]]))
    alone = splat_gaussians_cov(means[:, 1:], inv[:, 1:], torch.ones(1, 1), feats[:, 1:].detach(), grid,
                                support="cube", max_scales=torch.tensor([[1.0]]))
    torch.testing.assert_close(out, alone)
    out.sum().backward()
    assert feats.grad[0, 0, 0] == 0 and feats.grad[0, 1, 0] > 0
    # a NaN among a Gaussian's three scales drops it too; a fourth scale is refused
    three = splat_gaussians_cov(means, inv, torch.ones(1, 2), feats.detach(), grid, support="cube",
                                max_scales=torch.tensor([[[0.5, float("nan"), 1.0], [1.0, 0.5, 0.2]]]))
    torch.testing.assert_close(three, alone)
    with pytest.raises(ValueError, match=r"max_scales must have shape \[B, K\] or \[B, K, 3\]"):
        splat_gaussians_cov(means, inv, torch.ones(1, 2), feats, grid, support="cube", max_scales=torch.ones(1, 2, 4))


def test_probabilistic_mixture_float32_against_float64_on_wide_scales():
    # scales 0.01 - 1.8 m (aspect ratios up to 180), cube support, multiplier 4: float32 semantics stay within
    # 1e-3 of the same function in float64 (relative to their maximum), as docs/reliability.md states
    gen = torch.Generator().manual_seed(0)
    K, C = 600, 17
    grid = GridSpec.from_pc_range([-20, -20, -5, 20, 20, 3], 0.5)
    m = torch.rand(1, K, 3, generator=gen) * torch.tensor([10.0, 10.0, 6.0]) + torch.tensor([8.0, 8.0, -4.0])
    s = torch.rand(1, K, 3, generator=gen) * 1.79 + 0.01
    r = torch.randn(1, K, 4, generator=gen)
    o = torch.rand(1, K, generator=gen)
    f = torch.randn(1, K, C, generator=gen).softmax(-1)
    kw = dict(mode="probabilistic", support="cube", sigma=4.0)
    _, sem32 = splat_gaussians(m, s, r, o, f, grid, **kw)
    _, sem64 = splat_gaussians(*(t.double() for t in (m, s, r, o, f)), grid, **kw)
    err = (sem32.double() - sem64).abs()
    assert err.max() / sem64.abs().max() < 1e-3
    assert err.median() < 1e-7


def test_level_table_cache_stays_bounded():
    from stgs_kernels import _checks
    from stgs_kernels.sampling import op

    for h in range(1, 3 * _checks.CACHE_ENTRIES):
        table, start = op._level_table([(h, 2), (1, 1)], torch.device("cpu"))
        assert table.tolist() == [[h, 2], [1, 1]] and start.tolist() == [0, 2 * h]
        assert len(op._LEVEL_TABLES) <= _checks.CACHE_ENTRIES


def _second_derivative(out, leaves):
    """The gradient of ``out`` with a graph of its own (``create_graph=True``), then the gradient of that."""
    grads = torch.autograd.grad(out.square().sum(), leaves, create_graph=True, allow_unused=True)
    assert all(g is not None for g in grads) and any(g.requires_grad for g in grads)
    torch.autograd.grad(sum(g.sum() for g in grads), leaves, allow_unused=True)


@pytest.mark.parametrize("op", ["splat", "sampling", "conv"])
def test_second_derivatives_raise_naming_the_op(op):
    # the ops are differentiable once: a first gradient built with create_graph=True works (other parts of a
    # model may need their second derivatives), differentiating it again through our ops raises
    if op == "splat":
        grid = GridSpec.from_pc_range([-2, -2, -1, 2, 2, 1], 0.5)
        leaves = [torch.rand(1, 6, 3) * 2 - 1, torch.rand(1, 6, 3) * 0.3 + 0.2, torch.randn(1, 6, 4),
                  torch.rand(1, 6), torch.randn(1, 6, 3)]
        leaves = [t.requires_grad_() for t in leaves]
        out = splat_gaussians(*leaves, grid)
    elif op == "sampling":
        feats, points, cams, weights = _sampling_inputs(Q=6, P=2)
        leaves = feats + [points, weights]
        out = sample_multiview(feats, points, cams, IMAGE, weights)
    else:
        nb = gaussian_neighbours(torch.rand(1, 12, 3) * 3, 0.5, (0, 0, 0, 3, 3, 3), 3)
        leaves = [torch.randn(1, 12, 4).requires_grad_(), torch.randn(27, 4, 4).requires_grad_()]
        out = submanifold_conv3d(leaves[0], nb, leaves[1])
    with pytest.raises(RuntimeError, match=r"stgs::\w+backward is not differentiable \(no autograd formula"):
        _second_derivative(out, leaves)


def test_non_finite_and_fractional_sizes_and_ranges_are_refused():
    """NaN / inf / fractional sizes and ranges are refused naming the argument (they raised conversion errors or
    were cut silently before)."""
    from stgs_kernels import project_points
    from stgs_kernels.render.op import render_voxels

    for bad in ([float("nan"), -2, -2, 2, 2, 2], [-2, -2, -2, float("inf"), 2, 2]):
        with pytest.raises(ValueError, match="pc_range must be 6 finite numbers"):
            GridSpec.from_pc_range(bad, 0.5)
    with pytest.raises(ValueError, match="voxel_size must be a positive finite number"):
        GridSpec.from_pc_range([-2, -2, -2, 2, 2, 2], float("inf"))
    feats, points, cams, weights = _sampling_inputs(Q=3, P=2)
    for size in ((float("inf"), 48), (32.9, 48.9), (32, float("nan")), (32,)):
        with pytest.raises(ValueError, match="image_size"):
            project_points(points, cams, size)
        with pytest.raises(ValueError, match="image_size"):
            sample_multiview(feats, points, cams, size, weights)
    grid = GridSpec.from_pc_range([-2, -2, -2, 2, 2, 2], 1.0)
    labels = torch.full((1, *grid.shape), 17, dtype=torch.long)
    with pytest.raises(ValueError, match="image_size"):
        render_voxels(labels, grid, cams[:, :2].float(), (12.5, 16))


def test_options_that_do_nothing_in_the_additive_mode_are_refused():
    grid = GridSpec.from_pc_range([-2, -2, -2, 2, 2, 2], 0.5)
    m, s, r, o, f = (torch.rand(1, 6, n) for n in (3, 3, 4, 1, 2))
    for kwargs, name in (({"extras": True}, "extras"), ({"opacity_in_geometry": True}, "opacity_in_geometry")):
        with pytest.raises(ValueError, match=f"{name} is for mode='probabilistic'"):
            splat_gaussians(m, s + 0.2, r, o, f, grid, **kwargs)
        with pytest.raises(ValueError, match=f"{name} is for mode='probabilistic'"):
            splat_gaussians_cov(m, torch.eye(3).expand(1, 6, 3, 3), o, f, grid, **kwargs)
    occ, sem, density, prob = splat_gaussians(m, s + 0.2, r, o, f, grid, mode="probabilistic", extras=True,
                                              opacity_in_geometry=True)
    assert density.shape == occ.shape == prob.shape


def test_an_output_larger_than_the_device_memory_is_refused_before_allocating():
    """A grid whose output alone needs more than the machine's memory is refused with the size it would need
    (the allocation would run the machine out of memory before); a 16 TB one as well."""
    from stgs_kernels.splat.op import _device_bytes

    have = _device_bytes(torch.device("cpu"))
    if not have:
        pytest.skip("this platform does not tell its memory")
    m, s, r, o, f = (torch.rand(1, 2, n) for n in (3, 3, 4, 1, 4))
    side = int((have / (4 * 4)) ** (1 / 3)) + 50  # C = 4 float32 channels a voxel: just past the memory
    for shape in ((side, side, side), (20000, 20000, 10000)):
        grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=0.01, shape=shape)
        with pytest.raises(ValueError, match=r"the output grid needs [0-9.]+ GiB .* but the cpu device has"):
            splat_gaussians(m, s + 0.2, r, o, f, grid)


def test_progress_off_a_terminal_is_a_line_every_interval(capsys, monkeypatch):
    """With stderr not a terminal (a log, CI) progress is a line per interval and one at the end, naming the
    count, the postfix and the time left; nothing when progress is off."""
    from stgs import train

    monkeypatch.setattr(train.sys.stderr, "isatty", lambda: False, raising=False)
    clock = iter(range(0, 1000, 10))
    monkeypatch.setattr(train.time, "time", lambda: float(next(clock)))
    with train.progress_bar(6, "training", True, interval=25.0) as bar:
        for _ in range(6):
            bar.update(1)
            bar.set_postfix(loss="0.5000", refresh=False)
    lines = capsys.readouterr().err.strip().splitlines()
    # the fake clock moves 10 s a reading: a line once 25 s have passed since the last, and the end once
    assert lines == ["training: 3/6 steps, loss=0.5000, 40s, about 40s left",
                     "training: 6/6 steps, loss=0.5000, 1m20s"], lines
    with train.progress_bar(6, "training", False) as bar:
        bar.update(6)
    assert capsys.readouterr().err == ""
