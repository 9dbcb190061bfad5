"""CPU launches cut into ranges of threads run at once (``_warp.launch(..., split=...)``, ``_cpu_split``): every
thread runs once with its own index, outputs added to by several ranges are summed, errors reach the caller, and
the ops that split their launches give on several cores what they give on one."""

import os
import subprocess
import sys
import threading

import pytest
import torch
import warp as wp

from stgs_kernels import _cpu_split, _warp


@wp.kernel(enable_backward=False)
def _numbered_kernel(first: int, owned: wp.array(dtype=float), totals: wp.array(dtype=float)):
    i = wp.tid() + first
    owned[i] = float(i) * 2.0  # the caller poisons owned with NaN: a thread that never ran leaves one
    wp.atomic_add(totals, i % 3, 1.0)
    wp.atomic_add(totals, 3, float(i))


@pytest.fixture
def cores(monkeypatch):
    """``cores(n)``: split launches use n cores and cut ranges of any length."""

    def use(n):
        monkeypatch.setattr(_cpu_split, "cpu_threads", lambda: n)
        monkeypatch.setattr(_cpu_split, "MIN_THREADS_PER_RANGE", 1)

    return use


@pytest.mark.parametrize("dim,parts", [(1, 1), (7, 3), (10, 10), (5, 9), (1000, 7)])
def test_ranges_cover_every_thread_once(dim, parts):
    got = _cpu_split.ranges(dim, parts)
    assert len(got) == min(dim, parts)
    assert [f for f, _ in got] == [sum(c for _, c in got[:k]) for k in range(len(got))]
    assert sum(c for _, c in got) == dim
    assert max(c for _, c in got) - min(c for _, c in got) <= 1


def test_parts_follow_the_cores_and_the_minimum_range(monkeypatch):
    monkeypatch.setattr(_cpu_split, "cpu_threads", lambda: 4)
    assert _cpu_split.parts_for(3) == 3  # a grid-stride launch: one range per thread
    assert _cpu_split.parts_for(4) == 4
    assert _cpu_split.parts_for(5 * _cpu_split.MIN_THREADS_PER_RANGE - 1) == 4
    assert _cpu_split.parts_for(2 * _cpu_split.MIN_THREADS_PER_RANGE + 1) == 2
    monkeypatch.setattr(_cpu_split, "cpu_threads", lambda: 1)
    assert _cpu_split.parts_for(10_000) == 1


@pytest.mark.parametrize("n,dim", [(5, 1), (3, 1000), (4, 4), (7, 100)])
def test_a_split_launch_runs_every_thread_and_sums_shared_outputs(cores, monkeypatch, n, dim):
    cores(n)
    seen = []
    inner = _warp._cpu_launch

    def recording(kernel, d, inputs, *rest):
        seen.append((threading.get_ident(), inputs[0], d))
        inner(kernel, d, inputs, *rest)

    monkeypatch.setattr(_warp, "_cpu_launch", recording)
    owned = torch.full((dim,), float("nan"))
    totals = torch.zeros(4)
    _warp.launch(_numbered_kernel, dim, [0, owned, totals], like=owned, split="first", summed=("totals",))
    assert torch.equal(owned, torch.arange(dim, dtype=torch.float32) * 2.0)
    want = torch.tensor([float(((torch.arange(dim) % 3) == r).sum()) for r in range(3)] + [dim * (dim - 1) / 2])
    assert torch.equal(totals, want)
    parts = min(n, dim)
    assert sorted((f, d) for _, f, d in seen) == _cpu_split.ranges(dim, parts)
    if parts > 1:
        assert len({t for t, _, _ in seen}) > 1  # the ranges ran in more than one thread


def test_a_split_launch_names_its_arguments():
    owned = torch.zeros(4)
    with pytest.raises(TypeError, match="no argument 'start'"):
        _warp.launch(_numbered_kernel, 4, [0, owned, torch.zeros(4)], like=owned, split="start")


def test_an_error_in_a_range_reaches_the_caller_after_every_range_ends(cores):
    cores(4)
    finished = []

    def run_range(k, first, count):
        if k == 2:
            raise RuntimeError("range 2 failed")
        threading.Event().wait(0.05)
        finished.append(k)

    with pytest.raises(RuntimeError, match="range 2"):
        _cpu_split.run(_cpu_split.ranges(40, 4), run_range)
    assert sorted(finished) == [0, 1, 3]


def test_the_pool_is_made_anew_in_a_forked_child(monkeypatch):
    pool = _cpu_split._executor(2)
    assert _cpu_split._executor(2) is pool
    monkeypatch.setattr(_cpu_split.os, "getpid", lambda: -1)
    assert _cpu_split._executor(2) is not pool


def _sampling_case(B, Q, P, N, C, G, seed):
    from stgs_kernels.testing import random_levels, random_points, surround_lidar2img

    gen = torch.Generator().manual_seed(seed)
    shapes = [(8, 12), (4, 6), (3, 3)]
    cams = surround_lidar2img(B, N, (32, 48), jitter=0.3, generator=gen)
    pts = random_points(B, Q, P, extent=20.0, generator=gen)
    levels = random_levels(B, N, C, shapes, generator=gen)
    w = torch.rand(B, Q, P, N, len(shapes), G, generator=gen)
    return levels, pts, cams, w


@pytest.mark.parametrize("B,Q,P,N,C,G", [(1, 37, 3, 6, 8, 2), (2, 1500, 2, 4, 12, 3), (1, 5, 1, 1, 4, 1)])
def test_sampling_forward_on_several_cores_equals_one_core(cores, B, Q, P, N, C, G):
    """Rows split between cores (1,500 queries a batch: in query_order's order) give the one-core output bit for
    bit: every row is summed by one thread in the same order either way."""
    from stgs_kernels import sample_multiview

    levels, pts, cams, w = _sampling_case(B, Q, P, N, C, G, seed=Q)
    cores(1)
    want = sample_multiview(levels, pts, cams, (32, 48), w)
    for n in (2, 3, 7):
        cores(n)
        got = sample_multiview(levels, pts, cams, (32, 48), w)
        assert torch.equal(got, want), n


@pytest.mark.slow
def test_a_fresh_process_whose_first_launch_is_split(tmp_path):
    """The first launch of a kernel in a process, split, and the first after ``wp.config.enable_cpu_blocks`` changed:
    each range's thread loads the module through Warp, which must not happen in two threads at once (it crashed
    the process)."""
    script = tmp_path / "first.py"
    script.write_text(
        "import torch\n"
        "from stgs_kernels import _cpu_split, sample_multiview\n"
        "from test_cpu_split import _sampling_case\n"
        "_cpu_split.cpu_threads = lambda: 4\n"
        "levels, pts, cams, w = _sampling_case(1, 400, 2, 6, 8, 2, seed=0)\n"
        "out = sample_multiview(levels, pts, cams, (32, 48), w)\n"
        "_cpu_split.cpu_threads = lambda: 1\n"
        "assert torch.equal(out, sample_multiview(levels, pts, cams, (32, 48), w))\n"
        "import warp as wp\n"
        "wp.config.enable_cpu_blocks = True  # the module loaded anew for the CPU's blocks, split again\n"
        "_cpu_split.cpu_threads = lambda: 4\n"
        "assert torch.equal(out, sample_multiview(levels, pts, cams, (32, 48), w))\n"
        "print('ok')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-2000:]


@pytest.mark.parametrize("mode", ["additive", "probabilistic"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_splat_backward_on_several_cores_equals_one_core(cores, mode, dtype):
    """The splat backward's threads run at once, one per core, and the chunks of one Gaussian (many here: chunks of
    7 voxels) meet in different threads: each thread adds to its own copy of the gradients, summed at the end. The
    same gradients as on one core up to the order of the sums."""
    from stgs_kernels import GridSpec, splat_gaussians

    from helpers import random_gaussians, weighted_sum

    grid = GridSpec(origin=(-4.0, -3.0, -2.0), voxel_size=0.5, shape=(16, 12, 8))
    ins = random_gaussians(2, 45, 5, grid, "cpu", dtype=dtype, scale=(0.1, 0.9), seed=3)

    def grads():
        out = splat_gaussians(*ins, grid, mode=mode, sigma=3.0, chunk_size=7)
        return torch.autograd.grad(weighted_sum(out), ins)

    cores(1)
    want = grads()
    # float32: sums in another order, through the scales' gradient's cancellations, differ by ~1e-5 of the largest
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for n in (2, 5):
        cores(n)
        for name, g, w in zip(["means", "scales", "rotations", "opacities", "features"], grads(), want):
            scale = w.abs().max()
            torch.testing.assert_close(g / scale, w / scale, rtol=tol, atol=tol,
                                       msg=lambda m: f"{n} cores, grad {name}: {m}")


@pytest.mark.parametrize("mode", ["additive", "probabilistic"])
def test_splat_forward_on_several_cores_equals_one_core(cores, mode):
    """The gathering forward's voxels split between cores give the one-core sums bit for bit (each voxel sums its
    tile's list in the same order either way; no Gaussian here meets more than the binning's 27 tiles);
    ``"auto"`` gathers on several cores and scatters on one."""
    from stgs_kernels import GridSpec, splat_gaussians
    from stgs_kernels.splat import plan_splat

    from helpers import random_gaussians

    grid = GridSpec(origin=(-4.0, -3.0, -2.0), voxel_size=0.5, shape=(16, 12, 8))
    ins = [t.detach() for t in random_gaussians(2, 60, 5, grid, "cpu", scale=(0.1, 0.6), seed=4)]
    cores(1)
    assert plan_splat(2, 60, 5, grid, mode == "probabilistic", "cpu").tile == 0
    want = splat_gaussians(*ins, grid, mode=mode, algorithm="gather")
    for n in (2, 5):
        cores(n)
        assert plan_splat(2, 60, 5, grid, mode == "probabilistic", "cpu").tile > 0
        got = splat_gaussians(*ins, grid, mode=mode)
        for g, w in zip(got if isinstance(got, tuple) else (got,), want if isinstance(want, tuple) else (want,)):
            assert torch.equal(g, w), n


@pytest.mark.parametrize("with_feature_grad", [True, False])
def test_sampling_backward_on_several_cores_equals_one_core(cores, with_feature_grad):
    """The CPU's untiled backward split between cores: the rows' own gradients (points, weights) bit for bit, the
    feature gradient (scattered by rows of every range into the same pixels, each range into its own copy) to
    rounding; without a feature gradient no copy is made."""
    from stgs_kernels import sample_multiview

    levels, pts, cams, w = _sampling_case(2, 300, 3, 6, 8, 2, seed=5)
    levels = [t.requires_grad_(with_feature_grad) for t in levels]
    pts.requires_grad_()
    w.requires_grad_()
    wrt = [pts, w, *levels] if with_feature_grad else [pts, w]
    go = torch.randn(2, 300, 8, generator=torch.Generator().manual_seed(6))

    def grads():
        return torch.autograd.grad(sample_multiview(levels, pts, cams, (32, 48), w), wrt, go)

    cores(1)
    want = grads()
    for n in (2, 3, 7):
        cores(n)
        got = grads()
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1]), n
        for g, e in zip(got[2:], want[2:]):
            torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-6)
    assert torch.count_nonzero(want[1]) > 0 and (not with_feature_grad or torch.count_nonzero(want[2]) > 0)


def test_copies_of_summed_outputs_stay_within_their_budget(monkeypatch):
    monkeypatch.setattr(_cpu_split, "cpu_threads", lambda: 8)
    assert _cpu_split.parts_for(10_000) == 8
    assert _cpu_split.parts_for(10_000, copy_bytes=_cpu_split.COPY_BUDGET_BYTES // 3) == 4
    assert _cpu_split.parts_for(10_000, copy_bytes=_cpu_split.COPY_BUDGET_BYTES * 2) == 1


def test_a_split_launch_is_not_tiled():
    owned = torch.zeros(4)
    with pytest.raises(TypeError, match="neither tiled"):
        _warp.launch(_numbered_kernel, 4, [0, owned, torch.zeros(4)], like=owned, split="first", block_dim=8)


@pytest.mark.parametrize("algorithm", ["scatter", "gather"])
def test_splat_scatter_on_several_cores_equals_one_core(cores, monkeypatch, algorithm, plan_variant):
    """The scattering forward (every Gaussian, or the gather's Gaussians past 27 tiles: scales up to 2.5 m) on as
    many cores as it has voxel visits for, each range adding into its own copy of the grid: the one-core sums up
    to their order. The gather bins at most the GPU's 27 tiles a Gaussian here (the CPU's 125 would leave too
    few voxel visits to the scatter for a second core)."""
    from stgs_kernels import GridSpec, splat_gaussians
    from stgs_kernels.splat import custom_ops as ops
    from stgs_kernels.splat.plan import GATHER_MAX_TILES

    from helpers import random_gaussians

    if algorithm == "gather":
        plan_variant(max_tiles=GATHER_MAX_TILES)

    grid = GridSpec(origin=(-10.0, -10.0, -4.0), voxel_size=0.5, shape=(40, 40, 16))  # 10 x 10 x 4 tiles
    ins = [t.detach() for t in random_gaussians(2, 80, 5, grid, "cpu", scale=(0.1, 2.5), seed=4)]
    threads = []
    real = ops._scatter_threads
    monkeypatch.setattr(ops, "_scatter_threads", lambda *a: threads.append(real(*a)) or threads[-1])
    cores(1)
    want = splat_gaussians(*ins, grid, mode="probabilistic", algorithm=algorithm)
    assert threads == [1]
    cores(5)
    got = splat_gaussians(*ins, grid, mode="probabilistic", algorithm=algorithm)
    assert threads[-1] > 1
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6)


def test_scatter_threads_follow_the_voxel_visits(cores):
    from stgs_kernels.splat import custom_ops as ops

    cores(4)
    feats = torch.zeros(3, 2)
    assert ops._scatter_threads(feats, torch.tensor([0, 0, 0]), 8, 100) == 0  # nothing to scatter
    assert ops._scatter_threads(feats, torch.tensor([1, 2, 3]), 8, 100) == 1  # 24 visits: a copy would cost more
    assert ops._scatter_threads(feats, torch.tensor([10, 40, 75]), 8, 100) == 3  # 600 visits = 3 x 2 x 100
    assert ops._scatter_threads(feats, torch.tensor([0, 0, 10_000]), 8, 100) == 4


@pytest.mark.parametrize("whole_rows", [True, False])
def test_submanifold_conv_on_several_cores_equals_one_core(cores, conv_plan_variant, whole_rows):
    """The convolution's row gathers (owned rows) and scatters (pairs of one voxel in several ranges: a copy per
    range) split between cores: outputs and gradients as on one core up to summation order, with a thread per row
    (the CPU's) or per (row, channel) (the GPU's)."""
    from stgs_kernels import gaussian_neighbours, submanifold_conv3d

    conv_plan_variant(whole_rows=whole_rows)
    gen = torch.Generator().manual_seed(9)
    pc = (-5.0, -5.0, -2.0, 5.0, 5.0, 2.0)
    m = torch.rand(1, 400, 3, generator=gen) * torch.tensor([10.0, 10.0, 4.0]) + torch.tensor(pc[:3])
    m[0, 200:260] = m[0, 100:160]  # Gaussians sharing voxels
    f = torch.randn(1, 400, 6, generator=gen, requires_grad=True)
    w = torch.randn(27, 6, 5, generator=gen, requires_grad=True)
    go = torch.randn(1, 400, 5, generator=gen)
    nb = gaussian_neighbours(m, 0.5, pc, 3)

    def run():
        out = submanifold_conv3d(f, nb, w)
        return (out, *torch.autograd.grad(out, [f, w], go))

    cores(1)
    want = run()
    for n in (2, 5):
        cores(n)
        for g, e in zip(run(), want):
            torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-5)


def _bit_for_bit_on_cores(cores, run, counts=(2, 3, 7)) -> list:
    """``run()`` (a list of tensors) on one core, then on each count of ``counts``: every tensor equal bit for bit
    to the one-core one. Returns the one-core results."""
    cores(1)
    want = run()
    for n in counts:
        cores(n)
        for i, (g, e) in enumerate(zip(run(), want)):
            assert torch.equal(g, e), f"{n} cores: output {i}"
    return want


def test_rulebook_on_several_cores_equals_one_core(cores):
    """The rulebook's per-(Gaussian, plane) and per-(Gaussian, offset) threads split between cores (every element
    stored by one thread) give the one-core rulebook bit for bit, dropped Gaussians and shared voxels included."""
    import dataclasses

    from stgs_kernels import gaussian_neighbours

    gen = torch.Generator().manual_seed(11)
    pc = (-5.0, -5.0, -2.0, 5.0, 5.0, 2.0)
    m = torch.rand(2, 300, 3, generator=gen) * torch.tensor([11.0, 11.0, 4.4]) + torch.tensor([-5.5, -5.5, -2.2])
    m[:, 150:190] = m[:, 40:80]  # Gaussians sharing voxels
    m[1, 7] = float("nan")

    def run():
        nb = gaussian_neighbours(m, 0.5, pc, 5)
        # every field, the host ones (shape, bounds, counts) as tensors
        return [v if isinstance(v, torch.Tensor) else torch.tensor(v)
                for v in (getattr(nb, f.name) for f in dataclasses.fields(nb) if f.init)]

    _bit_for_bit_on_cores(cores, run)


def test_projection_on_several_cores_equals_one_core(cores):
    """``project_points``' (row, camera) threads and its backward's row threads split between cores give the
    one-core pixels, visibility and point gradient bit for bit (every element stored by one thread)."""
    from stgs_kernels import project_points
    from stgs_kernels.testing import surround_lidar2img

    gen = torch.Generator().manual_seed(12)
    points = (torch.rand(2, 37, 5, 3, generator=gen) * 40 - 20).requires_grad_()
    cams = surround_lidar2img(2, 6, (48, 64)).float()
    go = torch.randn(2, 37, 5, 6, 2, generator=gen)

    def run():
        pixels, visible = project_points(points, cams, (48, 64))
        return pixels, visible, *torch.autograd.grad(pixels, points, go)

    want = _bit_for_bit_on_cores(cores, run)
    assert want[1].any() and not want[1].all()


def test_render_on_several_cores_equals_one_core(cores):
    """The ray caster's pixel threads split between cores give the one-core pictures bit for bit."""
    from stgs_kernels import GridSpec
    from stgs_kernels.render import render_voxels
    from stgs_kernels.testing import surround_lidar2img

    grid = GridSpec(origin=(-6.0, -6.0, -1.0), voxel_size=0.5, shape=(24, 24, 8))
    gen = torch.Generator().manual_seed(13)
    labels = torch.randint(1, 18, grid.shape, generator=gen)
    labels[torch.rand(grid.shape, generator=gen) < 0.95] = 17
    labels[10:14, 10:14, :] = 17
    cams = surround_lidar2img(2, 3, (20, 28), height=1.2).float()

    keys = []

    def run():
        out = render_voxels(labels[None].expand(2, *grid.shape), grid, cams, (20, 28))
        keys[:] = list(out)
        return list(out.values())

    want = _bit_for_bit_on_cores(cores, run)
    assert (want[keys.index("label")] >= 0).any()


def test_cpu_threads_is_a_constant_to_torch_compile():
    # the package marks cpu_threads as torch.compiler.assume_constant_result does, without importing torch._dynamo
    def marked():
        return 0

    torch.compiler.assume_constant_result(marked)
    own = {k: v for k, v in vars(_cpu_split.cpu_threads).items() if not k.startswith("__")}
    assert own == {k: v for k, v in vars(marked).items() if not k.startswith("__")} != {}
    x = torch.arange(4.0)
    compiled = torch.compile(lambda t: t * _cpu_split.cpu_threads(), backend="eager", fullgraph=True)
    torch.testing.assert_close(compiled(x), x * torch.get_num_threads())


@pytest.mark.slow
def test_import_leaves_torch_dynamo_unloaded():
    # torch._dynamo costs seconds to import; the package needs it only once a user compiles
    code = ("import sys, stgs_kernels, stgs_kernels.compat.gaussianformer, stgs_kernels.compat.sparse4d; "
            "print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"
