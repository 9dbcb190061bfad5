"""Eager calls of the registered ops skip torch's dispatcher; anything the dispatcher must see goes through it."""

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from stgs_kernels import GridSpec, splat_gaussians
from stgs_kernels.render import custom_ops as render_ops
from stgs_kernels.splat import custom_ops as splat_ops


class _Seen(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops.append(str(func))
        return func(*args, **(kwargs or {}))


def _inputs(device, grad=False):
    gen = torch.Generator().manual_seed(0)
    s = (torch.rand(5, 3, generator=gen) + 0.1).to(device)
    r = torch.randn(5, 4, generator=gen).to(device)
    return s.requires_grad_(grad), r.requires_grad_(grad)


def _counting(monkeypatch, registered):
    calls = []
    real = registered.op

    def through(*args):
        calls.append(args)
        return real(*args)
    monkeypatch.setattr(registered, "op", through)
    return calls


def test_eager_calls_skip_the_dispatcher(device, monkeypatch):
    op = splat_ops._inverse_covariance
    calls = _counting(monkeypatch, op)
    s, r = _inputs(device)
    want = op(s, r, 1e-4)
    s, r = _inputs(device, grad=True)
    got = op(s, r, 1e-4)
    got.square().sum().backward()  # the backward op is eager too
    assert calls == []
    assert got.grad_fn is not None and s.grad is not None and torch.isfinite(s.grad).all()
    assert torch.equal(got.detach(), want)


@pytest.mark.parametrize("mode", ["additive", "probabilistic"])
def test_whole_eager_calls_and_their_backward_skip_the_dispatcher(device, monkeypatch, mode):
    # every registered op a public call and its backward use, each counted where it would enter the dispatcher: the
    # backward ops too, whose saved tensors (outputs with autograd history among them) must not send them there
    from stgs_kernels import gaussian_neighbours, submanifold_conv3d
    from stgs_kernels.compat.gaussianformer import LocalAggregator, ProbLocalAggregator
    from stgs_kernels.sparse_conv import custom_ops as conv_ops

    calls = []
    for module in (splat_ops, conv_ops):
        for name in dir(module):
            registered = getattr(module, name)
            if hasattr(registered, "op") and hasattr(registered, "_fn"):
                calls_of = _counting(monkeypatch, registered)
                calls.append((name, calls_of))
    gen = torch.Generator().manual_seed(3)
    grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=0.5, shape=(4, 4, 4))
    m = (torch.rand(1, 9, 3, generator=gen) * 2).to(device).requires_grad_()
    s = (torch.rand(1, 9, 3, generator=gen) * 0.3 + 0.2).to(device).requires_grad_()
    r = torch.randn(1, 9, 4, generator=gen).to(device).requires_grad_()
    o = torch.rand(1, 9, generator=gen).to(device).requires_grad_()
    f = torch.randn(1, 9, 3, generator=gen).to(device).requires_grad_()
    for support in ("ellipsoid", "cube"):
        out = splat_gaussians(m, s, r, o, f, grid, mode=mode, support=support)
        sum(t.square().sum() for t in (out if isinstance(out, tuple) else (out,))).backward()
    agg = (LocalAggregator if mode == "additive" else ProbLocalAggregator)(3.0, 4, 4, 4, [0.0, 0.0, 0.0], 0.5)
    pts = grid.centers(device).reshape(1, -1, 3)
    cov = (torch.eye(3) * 4.0).expand(1, 9, 3, 3).contiguous().to(device).requires_grad_()
    out = agg(pts, m, o, f, s.detach(), cov)
    sum(t.square().sum() for t in (out if isinstance(out, tuple) else (out,))).backward()
    nb = gaussian_neighbours(m.detach(), 0.5, [0.0, 0.0, 0.0, 2.0, 2.0, 2.0], 3)
    w = torch.randn(27, 3, 2, generator=gen).to(device).requires_grad_()
    submanifold_conv3d(f, nb, w).square().sum().backward()
    assert [(name, len(c)) for name, c in calls if c] == []
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in (m, s, r, o, f, cov, w))


def test_modes_and_subclasses_go_through_the_registered_op(device, monkeypatch):
    op = splat_ops._inverse_covariance
    calls = _counting(monkeypatch, op)
    s, r = _inputs(device)
    with _Seen() as seen:
        op(s, r, 1e-4)
    assert calls and any("stgs.inverse_covariance" in name for name in seen.ops)
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode() as mode:
        fake = op(mode.from_tensor(s), mode.from_tensor(r), 1e-4)
    assert tuple(fake.shape) == (5, 6) and len(calls) == 2
    compiled = torch.compile(lambda a, b: op(a, b, 1e-4), backend="aot_eager", fullgraph=True)
    assert torch.equal(compiled(s, r), op(s, r, 1e-4))


def test_the_eager_check_reads_each_tensor_argument_the_op_declares():
    """The eager check looks only at the positions the op's annotations declare as tensors and tensor lists (its
    schema's): a meta tensor or a subclass at any of them, or a tensor needing a gradient or a meta one inside a list,
    sends the call to the dispatcher, as the check over every argument does."""
    import inspect

    from stgs_kernels import _dispatch

    op = splat_ops._splat_grid
    names = list(inspect.signature(op._fn).parameters)
    assert [names[i] for i in op._tensors] == ["means", "inv_cov", "opacities", "features", "norm", "cube_radius",
                                               "flags", "fallback"]
    assert [names[i] for i in op._lists] == ["more"]
    t = torch.zeros(2, 3)
    args = [t] * 7 + [[t, t]] + [t] + [True, False, 1, 3.0, 1, [0.0, 0.0, 0.0], 0.5, [4, 4, 4], 32, 4, 27, 1e-9]
    assert len(args) == len(names)

    class Sub(torch.Tensor):
        pass

    def check(a):
        fast = _dispatch._eager(tuple(a), op._tensors, op._lists)
        assert fast == _dispatch._eager(tuple(a))  # the same verdict as over every argument
        return fast

    assert check(args)
    for i in op._tensors:
        for odd in (t.to("meta"), t.as_subclass(Sub)):
            assert not check(args[:i] + [odd] + args[i + 1:]), names[i]
    for odd in (t.clone().requires_grad_(), t.to("meta"), t.as_subclass(Sub)):
        assert not check(args[:7] + [[t, odd]] + args[8:])
    assert check(args[:7] + [[]] + args[8:])


def test_a_public_call_reaches_the_dispatcher_under_a_mode(device):
    grid = GridSpec.from_pc_range([-2, -2, -2, 2, 2, 2], 1.0)
    gen = torch.Generator().manual_seed(1)
    m, s, r, o, f = (torch.rand(1, 6, n, generator=gen).to(device) for n in (3, 3, 4, 1, 2))
    with _Seen() as seen:
        splat_gaussians(m, s + 0.2, r, o, f, grid)
    assert {"stgs.inverse_covariance.default", "stgs.splat_grid.default"} <= set(seen.ops)


def test_an_op_without_a_backward_keeps_the_custom_ops_behaviour(device, monkeypatch):
    """An input that needs a gradient goes to the custom op (which records it), not silently detached."""
    op = render_ops._raycast
    calls = _counting(monkeypatch, op)
    monkeypatch.setattr(op, "_fn", lambda *args: pytest.fail("the eager path took a call that needs gradients"))
    x = torch.zeros(3, device=device, requires_grad=True)
    with pytest.raises(Exception):
        op(x)  # wrong arguments: only where the call goes matters
    assert len(calls) == 1


@pytest.mark.filterwarnings("ignore:`torch.jit.trace` is deprecated:FutureWarning")  # still used, so still served
def test_tracing_and_function_modes_go_through_the_registered_op(monkeypatch):
    op = splat_ops._inverse_covariance
    calls = _counting(monkeypatch, op)
    s, r = _inputs("cpu")
    with torch.device("cpu"):  # a torch function mode
        op(s, r, 1e-4)
    assert len(calls) == 1
    traced = torch.jit.trace(lambda a, b: op(a, b, 1e-4), (s, r), check_trace=False)
    assert "stgs::inverse_covariance" in str(traced.graph) and len(calls) == 2
    gm = torch.fx.symbolic_trace(lambda a, b: op(a, b, 1e-4))
    assert any("inverse_covariance" in str(n.target) for n in gm.graph.nodes)


def test_meta_tensors_give_shapes_through_the_fake_implementations():
    """Meta tensors (shape inference, model init on ``device="meta"``) go through the registered ops' fake
    implementations: outputs of the CPU call's shapes on meta; an op whose output size depends on the values
    (the rulebook) says so instead of failing inside Warp."""
    from stgs_kernels import SubmanifoldConv3d, project_points, sample_multiview, splat_gaussians_cov

    grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=1.0, shape=(4, 3, 5))
    gen = torch.Generator().manual_seed(0)
    cpu = {"m": torch.rand(2, 5, 3, generator=gen) * 3, "s": torch.rand(2, 5, 3, generator=gen) + 0.2,
           "r": torch.randn(2, 5, 4, generator=gen), "a": torch.rand(2, 5, generator=gen),
           "f": torch.rand(2, 5, 7, generator=gen), "inv": torch.eye(3).expand(2, 5, 3, 3).contiguous()}
    meta = {k: v.to("meta") for k, v in cpu.items()}
    calls = []
    for mode in ("additive", "probabilistic"):
        for support in ("ellipsoid", "cube"):
            calls.append(lambda t, mode=mode, support=support: splat_gaussians(
                t["m"], t["s"], t["r"], t["a"], t["f"], grid, mode=mode, support=support))
            calls.append(lambda t, mode=mode, support=support: splat_gaussians_cov(
                t["m"], t["inv"], t["a"], t["f"], grid, mode=mode, support=support))
    B, N, Q, P, L, G, C = 1, 2, 3, 2, 2, 2, 4
    cam = {"feats": [torch.rand(B, N, C, 8, 8, generator=gen), torch.rand(B, N, C, 4, 4, generator=gen)],
           "pts": torch.rand(B, Q, P, 3, generator=gen) + torch.tensor([0.0, 0.0, 1.0]),
           "cams": torch.eye(4).expand(B, N, 4, 4).contiguous(), "w": torch.rand(B, Q, P, N, L, G, generator=gen)}
    cam_meta = {k: [x.to("meta") for x in v] if isinstance(v, list) else v.to("meta") for k, v in cam.items()}
    calls.append(lambda t: sample_multiview(t["feats"], t["pts"], t["cams"], (8, 8), t["w"]))
    calls.append(lambda t: project_points(t["pts"], t["cams"], (8, 8)))
    for i, call in enumerate(calls):
        inputs, inputs_meta = (cpu, meta) if i < 8 else (cam, cam_meta)
        want = call(inputs)
        got = call(inputs_meta)
        want, got = (want, got) if isinstance(want, tuple) else ((want,), (got,))
        assert [g.device.type for g in got] == ["meta"] * len(want), i
        assert [g.shape for g in got] == [w.shape for w in want], i
    with pytest.raises(ValueError, match="meta"):
        SubmanifoldConv3d(4, 5, 3)(torch.empty(1, 7, 4, device="meta"), torch.empty(1, 7, 3, device="meta"))
