"""Ops replayed as CUDA graphs (``stgs_kernels.cuda_graphs``): replays equal eager calls, results are the caller's,
overlapping calls and stale backwards are handled, failed captures fall back. On the CPU the graphs are
``stgs_kernels.testing.cpu_graph_replay``'s reruns, which keep the buffers as a CUDA graph does."""

import contextlib
import threading
import warnings

import pytest
import torch

import stgs_kernels as sk
from stgs_kernels import _graphs
from stgs_kernels.compat.gaussianformer import LocalAggregator, ProbLocalAggregator
from stgs_kernels.testing import cpu_graph_replay, random_levels, random_points, surround_lidar2img

GRID = sk.GridSpec(origin=(-2.0, -2.0, -1.0), voxel_size=0.5, shape=(8, 8, 4))


@pytest.fixture
def graphs(device):
    """``graphs(**options)``: the block's calls replayed as graphs on ``device``."""
    @contextlib.contextmanager
    def enter(**options):
        with (cpu_graph_replay() if device.type == "cpu" else contextlib.nullcontext()), sk.cuda_graphs(**options):
            yield
    sk.clear_cuda_graphs()
    yield enter
    sk.clear_cuda_graphs()


def counts_since(before: dict) -> dict:
    now = _graphs.graph_counts()
    return {k: now[k] - before[k] for k in now}


def splat_leaves(device, seed, K=20, C=5, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    tensors = [torch.rand(1, K, 3, generator=g) * 3 - 1.5, torch.rand(1, K, 3, generator=g) * 0.5 + 0.2,
               torch.randn(1, K, 4, generator=g), torch.rand(1, K, generator=g), torch.randn(1, K, C, generator=g)]
    return [t.to(device, dtype).requires_grad_() for t in tensors]


def splat(leaves, **kwargs):
    return sk.splat_gaussians(*leaves, GRID, **kwargs)


def out_and_grads(fn, leaves, seed=7):
    out = fn(leaves)
    g = torch.Generator().manual_seed(seed)
    weight = torch.randn(out.shape, generator=g, dtype=out.dtype).to(out.device)
    grads = torch.autograd.grad((out * weight).sum(), [t for t in leaves if t.requires_grad], allow_unused=True)
    return out.detach(), grads


def assert_same(a, b, device):
    # the same kernels on the same inputs: equal on the CPU, up to CUDA's atomics' summation order there
    tol = dict(rtol=0, atol=0) if device.type == "cpu" else dict(rtol=1e-10, atol=1e-12)
    for x, y in zip(a, b):
        if x is None or y is None:
            assert x is y
        else:
            torch.testing.assert_close(x, y, **tol)


def test_replays_equal_eager_calls_on_fresh_inputs(device, graphs):
    eager = [out_and_grads(splat, splat_leaves(device, s)) for s in range(4)]
    before = _graphs.graph_counts()
    with graphs():
        got = [out_and_grads(splat, splat_leaves(device, s)) for s in range(4)]
    c = counts_since(before)
    assert c["captures"] >= 1 and c["replays"] >= 3 and c["backward_captures"] >= 1 and c["backward_replays"] >= 3
    assert c["failures"] == 0
    for (o1, g1), (o2, g2) in zip(eager, got):
        assert_same((o1, *g1), (o2, *g2), device)


def test_results_stay_the_callers_after_later_replays(device, graphs):
    with torch.no_grad(), graphs():
        outs = [splat(splat_leaves(device, s)).clone() for s in range(2)]
        kept = [splat(splat_leaves(device, s)) for s in range(4)]
    for s in range(4):
        want = outs[0] if s == 0 else outs[1] if s == 1 else splat(splat_leaves(device, s)).detach()
        assert_same((kept[s],), (want,), device)


@pytest.mark.parametrize("max_instances", [1, 2])
def test_overlapping_calls_before_one_backward(device, graphs, max_instances):
    a, b, c = (splat_leaves(device, s) for s in range(3))

    def three():
        return splat(a) * 1.0 + splat(b) * 2.0 + splat(c) * 3.0

    eager = out_and_grads(lambda _: three(), a + b + c)
    before = _graphs.graph_counts()
    with graphs(max_instances=max_instances), warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        out_and_grads(lambda _: three(), a + b + c)  # first sight of the key, and captures
        got = out_and_grads(lambda _: three(), a + b + c)
        got = out_and_grads(lambda _: three(), a + b + c)
    assert_same((eager[0], *eager[1]), (got[0], *got[1]), device)
    assert counts_since(before)["eager"] >= 1  # with fewer instances than calls, the extra ones ran eagerly
    full = [w for w in said if "max_instances" in str(w.message)]
    assert len(full) == 1 and "stgs::" in str(full[0].message)  # said once


def test_a_freed_call_gives_back_its_instance(device, graphs):
    leaves = splat_leaves(device, 0)
    with graphs(max_instances=1):
        for _ in range(3):
            splat(leaves)  # with gradients, never differentiated: its graph is freed at once
        before = _graphs.graph_counts()
        out_and_grads(splat, leaves)
    c = counts_since(before)
    assert c["replays"] >= 1 and c["eager"] == 0


def test_a_stale_backward_raises_and_a_retained_one_repeats(device, graphs):
    leaves = splat_leaves(device, 0)
    with graphs():
        for _ in range(2):
            splat(leaves)
        out = splat(leaves)
        g1 = torch.autograd.grad(out.sum(), leaves, retain_graph=True)
        g2 = torch.autograd.grad(out.sum(), leaves, retain_graph=True)
        assert_same(g1, g2, device)
        splat(splat_leaves(device, 1)).sum().backward()  # the instance runs again
        with pytest.raises(RuntimeError, match="has run again since"):
            torch.autograd.grad(out.sum(), leaves)


def test_modes_and_keys(device, graphs):
    leaves = splat_leaves(device, 0)
    want = splat(leaves).detach()
    with graphs():
        for mode in (torch.no_grad, torch.inference_mode, contextlib.nullcontext):
            for _ in range(3):
                with mode():
                    assert_same((splat(leaves).detach(),), (want,), device)
        # another value of a setting, another shape: graphs of their own
        before = _graphs.graph_counts()
        for _ in range(3):
            other = splat(leaves, sigma=2.0).detach()
            small = splat([t[:, :7] for t in leaves]).detach()
        assert counts_since(before)["captures"] >= 2
    assert_same((other,), (splat(leaves, sigma=2.0).detach(),), device)
    assert_same((small,), (splat([t[:, :7] for t in leaves]).detach(),), device)


def test_strided_and_broadcast_inputs(device, graphs):
    leaves = splat_leaves(device, 0)
    wide = torch.randn(1, 20, 9, dtype=torch.float64, device=device)[..., 2:7].requires_grad_()
    opac = torch.full((1, 1), 0.5, dtype=torch.float64, device=device).expand(1, 20)
    args = [*leaves[:3], opac, wide]
    want = out_and_grads(lambda x: splat(x), args)
    with graphs():
        for _ in range(3):
            got = out_and_grads(lambda x: splat(x), args)
    assert_same((want[0], *want[1]), (got[0], *got[1]), device)


def test_forward_mode_ad_names_the_op(device, graphs):
    leaves = [t.detach() for t in splat_leaves(device, 0)]
    with graphs(), torch.no_grad():
        splat(leaves)
    with graphs():
        with pytest.raises((NotImplementedError, RuntimeError), match="stgs::"):
            torch.func.jvp(lambda f: splat([*leaves[:4], f]), (leaves[4],), (torch.ones_like(leaves[4]),))


def test_a_failed_capture_runs_eagerly_and_says_so(device, graphs, monkeypatch):
    class Refuses:
        def __init__(self, fn, device, pool=None):
            raise RuntimeError("operation not permitted when stream is capturing")

    leaves = splat_leaves(device, 0)
    want = out_and_grads(splat, leaves)
    with graphs():
        monkeypatch.setitem(_graphs.GRAPH_KINDS, device.type, Refuses)
        before = _graphs.graph_counts()
        with pytest.warns(RuntimeWarning, match="not captured as a CUDA graph"):
            for _ in range(3):
                got = out_and_grads(splat, leaves)
    assert counts_since(before)["failures"] >= 1
    assert_same((want[0], *want[1]), (got[0], *got[1]), device)


def test_threads_each_get_their_own_results(device, graphs):
    inputs = [splat_leaves(device, s) for s in range(4)]
    want = [out_and_grads(splat, x) for x in inputs]
    got = [None] * 4
    errors = []

    def work(i):
        try:
            with graphs():
                for _ in range(3):
                    got[i] = out_and_grads(splat, inputs[i])
        except Exception as e:  # noqa: BLE001 (reported below)
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    for w, g in zip(want, got):
        assert_same((w[0], *w[1]), (g[0], *g[1]), device)


def test_bad_options():
    with pytest.raises(ValueError, match="max_instances"):
        with sk.cuda_graphs(max_instances=0):
            pass


# every op family through the graphs: the same outputs and gradients as eagerly, several calls of fresh values


def _sampling(device, seed):
    g = torch.Generator().manual_seed(seed)
    levels = [t.to(device).requires_grad_() for t in random_levels(1, 2, 8, [(6, 9), (3, 5)], generator=g,
                                                                   dtype=torch.float32)]
    pts = random_points(1, 30, 2, generator=g, dtype=torch.float32).to(device).requires_grad_()
    cams = surround_lidar2img(1, 2, (32, 48), generator=g).float().to(device)
    w = torch.rand(1, 30, 2, 2, 2, 2, generator=g).to(device).requires_grad_()
    return [*levels, pts, w], lambda x: sk.sample_multiview(x[:2], x[2], cams, (32, 48), x[3])


def _conv(device, seed):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(1, 60, 3, generator=g) * 3 - 1.5).to(device)
    layer = sk.SubmanifoldConv3d(4, 6, kernel_size=3, grid_size=0.5, pc_range=(-2, -2, -1, 2, 2, 1)).to(device)
    feats = torch.randn(1, 60, 4, generator=g).to(device).requires_grad_()
    return [feats, layer.weight], lambda x: layer(x[0], means)


def _deform(device, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 4, 7, 9, generator=g)
    offset = torch.randn(2, 18, 7, 9, generator=g) * 2
    mask = torch.rand(2, 9, 7, 9, generator=g)
    weight = torch.randn(6, 4, 3, 3, generator=g)
    leaves = [t.to(device).requires_grad_() for t in (x, offset, mask, weight)]
    return leaves, lambda t: sk.deform_conv2d(t[0], t[1], t[3], padding=1, mask=t[2])


def _aggregator(device, seed, prob=False):
    g = torch.Generator().manual_seed(seed)
    K = 30
    means = (torch.rand(1, K, 3, generator=g) * 3 - 1.5)
    scales = torch.rand(1, K, 3, generator=g) * 0.4 + 0.2
    opac = torch.rand(1, K, 1, generator=g)
    feats = torch.rand(1, K, 4, generator=g)
    cov = torch.diag_embed(1 / scales ** 2)
    centres = GRID.centers().reshape(-1, 3)
    pts = centres[torch.randperm(centres.shape[0], generator=g)[:50]][None].to(device)
    leaves = [t.to(device).requires_grad_() for t in (means, opac, feats, cov)]
    agg = (ProbLocalAggregator if prob else LocalAggregator)(3.0, 8, 8, 4, [-2.0, -2.0, -1.0], 0.5).to(device)
    scales = scales.to(device)

    def call(t):
        out = agg(pts, t[0], t[1], t[2], scales, t[3])
        return out[0] if isinstance(out, tuple) else out
    return leaves, call


@pytest.mark.parametrize("family", ["sampling", "conv", "deform", "aggregator", "prob_aggregator"])
def test_every_op_family_replays_as_it_runs(device, graphs, family):
    make = {"sampling": _sampling, "conv": _conv, "deform": _deform, "aggregator": _aggregator,
            "prob_aggregator": lambda d, s: _aggregator(d, s, prob=True)}[family]
    calls = [make(device, s) for s in range(4)]
    want = [out_and_grads(fn, leaves) for leaves, fn in calls]
    before = _graphs.graph_counts()
    with graphs():
        got = [out_and_grads(fn, leaves) for leaves, fn in calls]
    c = counts_since(before)
    assert c["replays"] >= 2 and c["failures"] == 0
    tol = dict(rtol=0, atol=0) if device.type == "cpu" else dict(rtol=1e-5, atol=1e-6)
    for (o1, g1), (o2, g2) in zip(want, got):
        torch.testing.assert_close(o2, o1, **tol)
        for a, b in zip(g1, g2):
            torch.testing.assert_close(b, a, **tol)


@pytest.mark.parametrize("max_instances", [1, 8])
def test_the_model_trains_through_graphs_as_it_does_eagerly(device, graphs, max_instances):
    from test_model import tiny_batch

    from stgs.config import STGSConfig
    from stgs.model import STGS

    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    model = STGS(cfg).to(device).double()
    batch = {k: v.to(device).double() if isinstance(v, torch.Tensor) and v.is_floating_point() else
             v.to(device) if isinstance(v, torch.Tensor) else v for k, v in tiny_batch(cfg).items()}

    def step():
        model.zero_grad()
        loss = model.loss(model(batch), batch)["total"]
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in model.parameters() if p.grad is not None]

    want = step()
    before = _graphs.graph_counts()
    with graphs(max_instances=max_instances):
        for _ in range(3):
            got = step()
    c = counts_since(before)
    assert c["replays"] > 0 and c["backward_replays"] > 0 and c["failures"] == 0
    tol = dict(rtol=0, atol=0) if device.type == "cpu" else dict(rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(got[0], want[0], **tol)
    assert len(got[1]) == len(want[1])
    for a, b in zip(got[1], want[1]):
        torch.testing.assert_close(a, b, **tol)


def test_a_failed_backward_capture_runs_the_backward_eagerly(device, graphs, monkeypatch):
    made = []

    def forward_only(fn, dev, pool=None):
        made.append(fn)
        if len(made) > 1:  # the forward's capture goes through; the backward's is refused
            raise RuntimeError("operation not permitted when stream is capturing")
        return kind(fn, dev, pool)

    leaves = splat_leaves(device, 0)
    want = out_and_grads(splat, leaves)
    with graphs():
        kind = _graphs.GRAPH_KINDS[device.type]
        monkeypatch.setitem(_graphs.GRAPH_KINDS, device.type, forward_only)
        splat(leaves)  # first sight of the key
        with pytest.warns(RuntimeWarning, match="its backward was not captured"):
            got = [out_and_grads(splat, leaves) for _ in range(3)]
    assert len(made) == 2  # one refusal, then eager backwards without asking again
    for g in got:
        assert_same((want[0], *want[1]), (g[0], *g[1]), device)


def test_clearing_frees_what_the_graphs_hold(device, graphs):
    if device.type != "cuda":
        pytest.skip("what graphs hold is CUDA memory")
    import gc

    leaves = splat_leaves(device, 0, K=500)
    with graphs():
        for _ in range(3):
            out_and_grads(splat, leaves)
    torch.cuda.synchronize(device)
    held = torch.cuda.memory_allocated(device)
    sk.clear_cuda_graphs()
    gc.collect()
    assert torch.cuda.memory_allocated(device) < held
    assert not _graphs._entries
