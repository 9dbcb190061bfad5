"""The registered ops go through torch's dispatcher in every mode: eager, modes, fake tensors, tracing, meta."""

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from stgs_kernels import GridSpec, splat_gaussians
from stgs_kernels.splat import custom_ops as splat_ops


class _Seen(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops.append(str(func))
        return func(*args, **(kwargs or {}))


# a registered op with a backward to try the dispatch paths on: |A|^1/2 of inverse covariance entries [N, 6]
_OP = splat_ops._sqrt_det


def _inputs(device, grad=False):
    gen = torch.Generator().manual_seed(0)
    a = torch.rand(5, 3, 3, generator=gen)
    a = a @ a.transpose(1, 2) + torch.eye(3)
    return a.flatten(1)[:, [0, 1, 2, 4, 5, 8]].contiguous().to(device).requires_grad_(grad)


def test_eager_calls_and_their_backward_go_through_the_dispatcher(device):
    """A public call and its backward enter torch's dispatcher as the registered ops (what a dispatch mode, the
    profiler and every torch subsystem see), for every family."""
    from stgs_kernels import gaussian_neighbours, submanifold_conv3d
    from stgs_kernels.compat.gaussianformer import LocalAggregator

    gen = torch.Generator().manual_seed(3)
    grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=0.5, shape=(4, 4, 4))
    m = (torch.rand(1, 9, 3, generator=gen) * 2).to(device).requires_grad_()
    s = (torch.rand(1, 9, 3, generator=gen) * 0.3 + 0.2).to(device).requires_grad_()
    r = torch.randn(1, 9, 4, generator=gen).to(device).requires_grad_()
    o = torch.rand(1, 9, generator=gen).to(device).requires_grad_()
    f = torch.randn(1, 9, 3, generator=gen).to(device).requires_grad_()
    nb = gaussian_neighbours(m.detach(), 0.5, [0.0, 0.0, 0.0, 2.0, 2.0, 2.0], 3)
    w = torch.randn(27, 3, 2, generator=gen).to(device).requires_grad_()
    cov = (torch.eye(3) * 4.0).expand(1, 9, 3, 3).contiguous().to(device).requires_grad_()
    agg = LocalAggregator(3.0, 4, 4, 4, [0.0, 0.0, 0.0], 0.5)
    with _Seen() as seen:
        out = splat_gaussians(m, s, r, o, f, grid, mode="probabilistic")
        loss = sum(t.square().sum() for t in out)
        loss = loss + agg(grid.centers(device).reshape(1, -1, 3), m, o, f, s.detach(), cov).square().sum()
        loss = loss + submanifold_conv3d(f, nb, w).square().sum()
        loss.backward()
    want = {"stgs.splat_gaussians_grid", "stgs.splat_gaussians_grid_backward", "stgs.splat_grid_query",
            "stgs.splat_grid_query_backward", "stgs.submanifold_conv", "stgs.submanifold_conv_backward"}
    assert want <= {name.rsplit(".", 1)[0] for name in seen.ops}
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in (m, s, r, o, f, cov, w))


def test_modes_and_subclasses_go_through_the_registered_op(device):
    op = _OP
    a = _inputs(device)
    with _Seen() as seen:
        op(a)
    assert any("stgs.sqrt_det" in name for name in seen.ops)
    from torch._subclasses.fake_tensor import FakeTensorMode

    with FakeTensorMode() as mode:
        fake = op(mode.from_tensor(a))
    assert tuple(fake.shape) == (5,)
    compiled = torch.compile(lambda x: op(x), backend="aot_eager", fullgraph=True)
    assert torch.equal(compiled(a), op(a))


def test_keyword_arguments_bind_as_positional_ones(device):
    op = _OP
    a = _inputs(device)
    assert torch.equal(op(inv_cov=a), op(a))


def test_a_public_call_reaches_the_dispatcher_under_a_mode(device):
    grid = GridSpec.from_pc_range([-2, -2, -2, 2, 2, 2], 1.0)
    gen = torch.Generator().manual_seed(1)
    m, s, r, o, f = (torch.rand(1, 6, n, generator=gen).to(device) for n in (3, 3, 4, 1, 2))
    with _Seen() as seen:
        splat_gaussians(m, s + 0.2, r, o, f, grid)
    assert {"stgs.splat_gaussians_grid.default"} <= set(seen.ops)


def test_an_op_without_a_backward_says_so_when_differentiated(device):
    """An op registered without a backward, given an input that needs a gradient, raises naming itself when the
    backward reaches it, rather than detaching silently."""
    inv = torch.eye(3, device=device)[[0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]].expand(4, 6).contiguous()
    inv.requires_grad_()
    out = splat_ops._sqrt_det_backward(torch.ones(4, device=device), inv)
    with pytest.raises(RuntimeError, match=r"stgs::sqrt_det_backward is not differentiable \(no autograd formula"):
        out.sum().backward()


@pytest.mark.filterwarnings("ignore:`torch.jit.trace` is deprecated:FutureWarning")  # still used, so still served
def test_tracing_and_function_modes_go_through_the_registered_op():
    op = _OP
    a = _inputs("cpu")
    with torch.device("cpu"), _Seen() as seen:  # a torch function mode
        op(a)
    assert any("stgs.sqrt_det" in name for name in seen.ops)
    traced = torch.jit.trace(lambda x: op(x), (a,), check_trace=False)
    assert "stgs::sqrt_det" in str(traced.graph)
    gm = torch.fx.symbolic_trace(lambda x: op(x))
    assert any("sqrt_det" in str(n.target) for n in gm.graph.nodes)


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


def test_every_public_function_documents_each_argument():
    """``help()`` shows every public function's docstring, and it names each of the function's arguments."""
    import inspect

    import stgs_kernels

    for name in stgs_kernels.__all__:
        obj = getattr(stgs_kernels, name)
        if not callable(obj):
            continue
        doc = inspect.getdoc(obj) or ""
        assert len(doc) > 80, name
        if inspect.isfunction(obj):
            missing = [p for p in inspect.signature(obj).parameters if p not in doc]
            assert not missing, (name, missing)
