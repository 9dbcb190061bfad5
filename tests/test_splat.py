"""splat_gaussians / splat_gaussians_cov against the pure-torch reference."""

import math

import pytest
import torch

from stgs_kernels import GridSpec, splat_gaussians, splat_gaussians_cov
from stgs_kernels.splat import reference as ref
from stgs_kernels.splat.custom_ops import _splat_support, gaussian_covariance

from helpers import as_tuple, assert_close, random_gaussians, weighted_sum

SMALL = GridSpec(origin=(-4.0, -3.0, -2.0), voxel_size=0.5, shape=(16, 12, 8))
ODD = GridSpec(origin=(1.3, -2.1, 0.4), voxel_size=0.37, shape=(9, 14, 5))
MODES = ["additive", "probabilistic"]
SUPPORTS = ["ellipsoid", "cube"]


def _poison(monkeypatch):
    """Every uninitialised output of the splatting ops filled with NaN (floats), -7 (indices) or True (flags)."""
    from stgs_kernels.splat import custom_ops as ops

    monkeypatch.setattr(ops, "_empty", lambda like, *shape: like.new_full(shape, float("nan")))
    monkeypatch.setattr(ops, "_empty_index", lambda like, dtype, *shape: torch.full(shape, -7, dtype=dtype,
                                                                                    device=like.device))


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("support", SUPPORTS)
@pytest.mark.parametrize("B,K,C,grid", [(1, 1, 1, SMALL), (2, 37, 5, SMALL), (3, 120, 18, ODD)])
def test_forward_matches_reference(device, mode, support, B, K, C, grid):
    ins = random_gaussians(B, K, C, grid, device)
    out = splat_gaussians(*ins, grid, mode=mode, support=support)
    expected = ref.splat_gaussians(*[t.double().cpu() for t in ins], grid, mode=mode, support=support)
    # float32 exp(-q/2) carries a relative error of about q * 6e-8; the cube's corners reach q ~ 50, and
    # normalised semantics there are ratios of such tail values (seen: 1.2e-5 off on 1 voxel of 15,360)
    atol = 1e-4 if (mode, support) == ("probabilistic", "cube") else 1e-5
    assert_close(out, expected, rtol=1e-4, atol=atol, what=f"{mode}/{support}")
    for o in as_tuple(out):
        assert o.dtype == torch.float32 and o.device.type == device.type


@pytest.mark.parametrize("mode", MODES)
def test_probabilistic_opacity_in_geometry_and_extras(device, mode):
    ins = random_gaussians(2, 30, 4, SMALL, device)
    kw = dict(mode=mode) if mode == "additive" else dict(mode=mode, opacity_in_geometry=True, extras=True)
    out = splat_gaussians(*ins, SMALL, **kw)
    expected = ref.splat_gaussians(*[t.double().cpu() for t in ins], SMALL, **kw)
    assert_close(out, expected, rtol=1e-4, atol=1e-5, what=mode)
    if mode == "probabilistic":
        occ, sem, density, prob = out
        assert ((occ >= 0) & (occ <= 1)).all()
        # semantics are a convex combination of the features: within their per-channel range
        f = ins[4].detach()
        lo = f.min(1).values[:, :, None, None, None] - 1e-5
        hi = f.max(1).values[:, :, None, None, None] + 1e-5
        assert ((sem >= lo) & (sem <= hi)).all()


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("support", SUPPORTS)
def test_gradients_match_reference(device, mode, support):
    # sigma = 5: a voxel on a support face has g <= exp(-12.5), so a one-ulp difference in where the face
    # falls cannot show at this tolerance
    ins = random_gaussians(2, 60, 6, SMALL, device)
    out = splat_gaussians(*ins, SMALL, mode=mode, support=support, sigma=5.0)
    grads = torch.autograd.grad(weighted_sum(out), ins)
    ins64 = [t.detach().double().cpu().requires_grad_() for t in ins]
    expected = torch.autograd.grad(weighted_sum(ref.splat_gaussians(*ins64, SMALL, mode=mode, support=support,
                                                                   sigma=5.0)), ins64)
    for name, g, e in zip(["means", "scales", "rotations", "opacities", "features"], grads, expected):
        scale = e.abs().max().item() + 1e-12
        assert_close(g / scale, e / scale, rtol=1e-3, atol=2e-4, what=f"grad {name}")


@pytest.mark.parametrize("mode", MODES)
def test_gradients_realistic_size(device, mode):
    grid = GridSpec.from_pc_range([-20, -20, -5, 20, 20, 3], 0.5)
    ins = random_gaussians(1, 3000, 18, grid, device, scale=(0.08, 0.64))
    out = splat_gaussians(*ins, grid, mode=mode, sigma=5.0)
    grads = torch.autograd.grad(weighted_sum(out), ins)
    ins64 = [t.detach().double().cpu().requires_grad_() for t in ins]
    expected = torch.autograd.grad(weighted_sum(ref.splat_gaussians(*ins64, grid, mode=mode, sigma=5.0)), ins64)
    for name, g, e in zip(["means", "scales", "rotations", "opacities", "features"], grads, expected):
        rel = (g.double().cpu() - e).norm() / e.norm()
        assert rel < 1e-4, f"grad {name}: relative error {rel:.2e}"


@pytest.mark.parametrize("in_kernel", [None, True, False])
@pytest.mark.parametrize("channels", [4, 18, 24])
@pytest.mark.parametrize("mode", MODES)
def test_backward_takes_output_gradients_in_any_layout(device, mode, channels, in_kernel, plan_variant):
    """The one-pass backward reads the output gradient's rows as 4-vectors: a gradient laid out [B, C, X, Y, Z]
    (strided channels, what torch.randn of the output's shape gives), a broadcast one (``out.sum()``'s) and one in
    the output's own channels-last layout give the same input gradients, with and without padding to add (4 and 24
    channels fill whole rows, 18 do not); the rows padded and the sums zeroed the device's way, by
    ``backward_inputs_kernel`` and by torch."""
    if in_kernel is not None:
        plan_variant(backward_inputs_in_kernel=in_kernel)
    ins = random_gaussians(1, 60, channels, SMALL, device)
    out = splat_gaussians(*ins, SMALL, mode=mode)
    outs = as_tuple(out)
    strided = [torch.randn(o.shape, generator=torch.Generator().manual_seed(i)).to(device) for i, o in enumerate(outs)]
    own = [g.permute(0, 2, 3, 4, 1).contiguous().permute(0, 4, 1, 2, 3) if g.dim() == 5 else g.clone()
           for g in strided]
    assert strided[-1].dim() != 5 or strided[-1].permute(0, 2, 3, 4, 1).stride(-1) != 1
    # two float32 calls whose CUDA atomics add in different orders: each gradient is a sum of terms of both signs,
    # so the error scales with the largest gradient (a layout bug is off by O(1))
    want = torch.autograd.grad(outs, ins, own, retain_graph=True)
    got = torch.autograd.grad(outs, ins, strided, retain_graph=True)
    for name, g, w in zip(["means", "scales", "rotations", "opacities", "features"], got, want):
        assert_close(g, w, rtol=1e-5, atol=3e-5 * w.abs().max().item(), what=f"strided gradient, {name}")
    ones = [torch.ones((), device=device).expand(o.shape) for o in outs]
    want = torch.autograd.grad(outs, ins, [t.contiguous() for t in ones], retain_graph=True)
    got = torch.autograd.grad(outs, ins, ones)
    for name, g, w in zip(["means", "scales", "rotations", "opacities", "features"], got, want):
        assert_close(g, w, rtol=1e-5, atol=3e-5 * w.abs().max().item(), what=f"broadcast gradient, {name}")


@pytest.mark.parametrize("in_kernel", [True, False])
@pytest.mark.parametrize("channels", [4, 18, 30])
@pytest.mark.parametrize("mode", MODES)
def test_backward_inputs_either_way_against_reference(device, mode, channels, in_kernel, monkeypatch, plan_variant):
    """The backward's padded gradient rows and zeroed sums from ``backward_inputs_kernel`` and from torch, every
    buffer of the op poisoned: the input gradients match the float64 reference with rows padded (18 channels),
    rows wide already (4) and the two-pass paths of more than 24 channels (30)."""
    _poison(monkeypatch)
    plan_variant(backward_inputs_in_kernel=in_kernel)
    ins = random_gaussians(2, 40, channels, SMALL, device, seed=11)
    grads = torch.autograd.grad(weighted_sum(splat_gaussians(*ins, SMALL, mode=mode)), ins)
    ins64 = [t.detach().double().cpu().requires_grad_() for t in ins]
    expected = torch.autograd.grad(weighted_sum(ref.splat_gaussians(*ins64, SMALL, mode=mode)), ins64)
    for name, g, e in zip(["means", "scales", "rotations", "opacities", "features"], grads, expected):
        rel = (g.double().cpu() - e).norm() / e.norm()
        assert rel < 1e-4, f"grad {name}: relative error {rel:.2e}"


@pytest.mark.parametrize("channels", [4, 18, 24])
@pytest.mark.parametrize("mode", MODES)
def test_one_pass_backward_of_each_row_width_against_reference(device, mode, channels, monkeypatch, plan_variant):
    """The one-pass backward of each row width (4, 20, 24 channels; the probabilistic mode adds 2), two batch
    entries, several chunks a Gaussian, some partial, every buffer poisoned: float32 gradients against the float64
    reference, and the float64 op's at 1e-9, where a voxel missed or walked twice shows."""
    _poison(monkeypatch)
    plan_variant(chunk_size=7)
    ins = random_gaussians(2, 50, channels, SMALL, device, seed=13, scale=(0.1, 0.9))
    ins64 = [t.detach().double().cpu().requires_grad_() for t in ins]
    expected = torch.autograd.grad(weighted_sum(ref.splat_gaussians(*ins64, SMALL, mode=mode)), ins64)
    grads = torch.autograd.grad(weighted_sum(splat_gaussians(*ins, SMALL, mode=mode)), ins)
    on = [t.detach().double().to(device).requires_grad_() for t in ins]
    grads64 = torch.autograd.grad(weighted_sum(splat_gaussians(*on, SMALL, mode=mode)), on)
    for name, g, g64, e in zip(["means", "scales", "rotations", "opacities", "features"], grads, grads64, expected):
        rel = (g.double().cpu() - e).norm() / e.norm()
        assert rel < 1e-4, f"grad {name}: relative error {rel:.2e}"
        assert_close(g64.cpu(), e, rtol=1e-9, atol=1e-9 * e.abs().max().item(), what=f"float64 grad {name}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_backward_inputs_kernel_against_torch(device, dtype, monkeypatch):
    """``backward_inputs_kernel`` stores every element: poisoned rows become the gradient padded with zeros (a
    contiguous gradient, a channel-strided one, a broadcast one, batches of 1 and 3, no padding to add), poisoned
    sums become zeros (each of the three outputs the longest once), and no rows leave the rows alone; the same
    through torch, which takes outputs past the kernel's bound."""
    from stgs_kernels.splat import custom_ops as ops

    gen = torch.Generator().manual_seed(5)
    for B, V, C, P, layout in [(1, 7, 18, 24, "contiguous"), (3, 50, 5, 8, "strided"), (2, 9, 4, 4, "strided"),
                               (1, 33, 3, 4, "broadcast"), (3, 1, 1, 4, "contiguous")]:
        grad = torch.randn(B, V, C, generator=gen, dtype=dtype)
        if layout == "strided":
            grad = torch.randn(B, C, V, generator=gen, dtype=dtype).transpose(1, 2)
        elif layout == "broadcast":
            grad = torch.randn((), generator=gen, dtype=dtype).expand(B, V, C)
        grad = grad.to(device)
        for limit in (ops.MAX_INPUT_ELEMENTS, 3):  # the kernel, and torch past its bound
            monkeypatch.setattr(ops, "MAX_INPUT_ELEMENTS", limit)
            rows = torch.full((B, V, P), float("nan"), dtype=dtype, device=device)
            # the longest output sets the thread count: rows, then each of the sums
            for n_a, n_b in [(3, 5), (B * V * P, 2), (1, B * V * P + 7)]:
                sums_a = torch.full((n_a,), float("nan"), dtype=dtype, device=device)
                sums_b = torch.full((n_b,), float("nan"), dtype=dtype, device=device)
                ops._backward_inputs(grad, rows, sums_a, sums_b)
                want = torch.nn.functional.pad(grad, (0, P - C))
                assert torch.equal(rows, want), (B, V, C, P, layout, limit)
                assert (sums_a == 0).all() and (sums_b == 0).all(), (n_a, n_b, limit)
                rows.fill_(float("nan"))
            sums_b.fill_(float("nan"))
            ops._backward_inputs(grad, None, sums_a[:0], sums_b)
            assert (sums_b == 0).all() and rows.isnan().all(), "no rows: only the sums are written"
    empty = torch.empty(0, dtype=dtype, device=device)
    ops._backward_inputs(torch.empty(1, 0, 3, dtype=dtype, device=device), None, empty, empty)  # nothing to do


@pytest.mark.parametrize("wide", [False, True])
@pytest.mark.parametrize("mode", MODES + ["probabilistic, opacity in geometry"])
@pytest.mark.parametrize("support", SUPPORTS)
def test_gradcheck_float64(device, mode, support, wide, plan_variant):
    # wide: the backward in one pass (backward_kernels.ROW_KERNELS, the default up to 24 channels); not wide:
    # the paths of more channels (two passes on CUDA, the feature gradient added per voxel on the CPU)
    plan_variant(wide_backward=wide)
    grid = GridSpec(origin=(-1.5, -1.5, -1.0), voxel_size=0.5, shape=(6, 6, 4))
    ins = random_gaussians(2, 3, 2, grid, device, dtype=torch.float64, scale=(0.3, 0.8), margin=0.0)
    in_geometry = mode.endswith("opacity in geometry")

    def fn(*args):
        return splat_gaussians(*args, grid, mode=mode.split(",")[0], support=support, opacity_in_geometry=in_geometry)

    assert torch.autograd.gradcheck(fn, ins, eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("layout", ["3x3", "6"])
@pytest.mark.parametrize("mode", MODES)
def test_cov_entry_matches_scale_rotation_entry(device, mode, layout):
    m, s, r, a, f = random_gaussians(2, 40, 3, SMALL, device)
    inv6 = ref.inverse_covariance(s, r)
    inv = ref.full_matrix(inv6) if layout == "3x3" else inv6
    for support in SUPPORTS:
        got = splat_gaussians_cov(m, inv, a, f, SMALL, mode=mode, support=support,
                                  max_scales=s.detach().amax(-1))
        want = splat_gaussians(m, s, r, a, f, SMALL, mode=mode, support=support)
        # two float32 paths that round the inverse covariance differently (torch's here, the op's own there);
        # probabilistic mode's products of (1 - alpha g) amplify it: 1 element in 9,216 off by 3e-5 abs /
        # 3e-3 rel on 2 of 500 random draws at the former atol 1e-5 (a real bug is off by O(1))
        assert_close(got, tuple(w.detach() for w in as_tuple(want)), rtol=1e-3, atol=1e-4, what=support)
        # the three scales instead of their largest: the kernel takes the largest, the same boxes and sums (up
        # to the order of the GPU's atomic adds)
        three = splat_gaussians_cov(m, inv, a, f, SMALL, mode=mode, support=support, max_scales=s.detach())
        assert_close(three, tuple(g.detach() for g in as_tuple(got)), rtol=1e-6, atol=1e-6, what=support)
    # without max_scales the cube radius comes from the eigenvalues of inv_cov
    got = splat_gaussians_cov(m, inv, a, f, SMALL, mode=mode, support="cube")
    want = ref.splat_gaussians_cov(m.double().cpu(), inv.double().cpu(), a.double().cpu(), f.double().cpu(),
                                   SMALL, mode=mode, support="cube")
    assert_close(got, want, rtol=1e-4, atol=1e-5, what="cube from eigenvalues")


def test_gradcheck_cov_entry(device):
    grid = GridSpec(origin=(-1.5, -1.5, -1.0), voxel_size=0.5, shape=(6, 6, 4))
    m, s, r, a, f = random_gaussians(1, 3, 2, grid, device, dtype=torch.float64, scale=(0.3, 0.8), margin=0.0)
    inv = ref.inverse_covariance(s, r).detach().requires_grad_()
    for mode in MODES:
        assert torch.autograd.gradcheck(lambda *x: splat_gaussians_cov(*x, grid, mode=mode), (m, inv, a, f),
                                        eps=1e-6, atol=1e-6, rtol=1e-4)


def test_cov_3x3_uses_the_symmetric_part(device):
    """A [B, K, 3, 3] inverse covariance counts as its symmetric part: the same values as that part's 6 entries,
    and float64 gradients (gradcheck) that split each off-diagonal term between its two entries."""
    grid = GridSpec(origin=(-1.5, -1.5, -1.0), voxel_size=0.5, shape=(6, 6, 4))
    m, s, r, a, f = random_gaussians(1, 3, 2, grid, device, dtype=torch.float64, scale=(0.3, 0.8), margin=0.0)
    full = ref.full_matrix(ref.inverse_covariance(s, r)).detach()
    skew = torch.randn(full.shape, dtype=full.dtype, generator=torch.Generator().manual_seed(5)).to(device) * 0.3
    lopsided = (full + skew - skew.transpose(-1, -2)).requires_grad_()  # symmetric part: full
    got = splat_gaussians_cov(m, lopsided, a, f, grid)
    want = splat_gaussians_cov(m, ref.inverse_covariance(s, r).detach(), a, f, grid)
    assert_close(got, want, rtol=1e-12, atol=1e-12, what="3x3 against its 6 entries")
    (grad,) = torch.autograd.grad(got, lopsided, torch.randn_like(got))
    assert_close(grad, grad.transpose(-1, -2), rtol=0, atol=0, what="split off-diagonal gradient")
    assert torch.autograd.gradcheck(lambda x: splat_gaussians_cov(m, x, a, f, grid), (lopsided,),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sqrt_det_against_float64_torch(device, dtype, monkeypatch):
    """``stgs::sqrt_det`` (the probabilistic normaliser of the cov entry) against torch's float64 determinant:
    random, thin (cond 1e6) and singular / indefinite matrices (clamped to the dtype's tiny), every row written
    (the op's buffers poisoned); its gradient against float64 autograd, and float64 gradcheck."""
    from stgs_kernels.splat.custom_ops import _sqrt_det

    _poison(monkeypatch)
    gen = torch.Generator().manual_seed(11)
    s = torch.cat([torch.rand(300, 3, generator=gen) * 2 + 0.05, torch.tensor([[1e-3, 1.0, 1e3], [0.2, 0.2, 0.2]])])
    r = torch.randn(s.shape[0], 4, generator=gen)
    inv6 = ref.inverse_covariance(s.double(), r.double())
    bad = torch.tensor([[0.0] * 6, [1.0, 2.0, 0.0, 1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 1.0, 0.0, -1.0]],
                       dtype=torch.float64)  # zero, indefinite, negative determinant
    inv6 = torch.cat([inv6, bad]).to(dtype)

    def torch_sqrt_det(a):
        a00, a01, a02, a11, a12, a22 = a.double().unbind(-1)
        det = a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02) + a02 * (a01 * a12 - a11 * a02)
        return det.clamp_min(torch.finfo(dtype).tiny).sqrt()

    x = inv6.to(device).requires_grad_()
    got = _sqrt_det(x)
    want = torch_sqrt_det(inv6.requires_grad_())
    assert got.dtype == dtype and torch.isfinite(got).all()
    # the thin matrix (row 300, condition number 1e12) loses about 1e12 ulps of cancellation in any spelling of
    # the determinant, so two correct float64 evaluations (FMA on CUDA, none here) differ there by ~1e-4
    rtol = torch.full((inv6.shape[0],), 1e-6 if dtype == torch.float32 else 1e-12, dtype=torch.float64)
    rtol[300] = 1e-3
    err = (got.detach().cpu().double() - want.detach()).abs() / want.detach().abs()
    assert torch.all(err <= rtol), f"values: worst row {int((err / rtol).argmax())}, relative error {err.max():.3g}"
    g = torch.rand(got.shape, generator=gen, dtype=torch.float64)
    (grad,) = torch.autograd.grad(got, x, g.to(device, dtype))
    (grad_want,) = torch.autograd.grad(want, inv6, g)
    thin = torch.arange(inv6.shape[0]) == 300
    assert_close(grad[~thin.to(device)], grad_want[~thin].to(dtype), rtol=1e-5 if dtype == torch.float32 else 1e-10,
                 atol=1e-30, what="gradient")
    assert_close(grad[thin.to(device)], grad_want[thin].to(dtype), rtol=1e-3, atol=0, what="gradient, thin row")
    if dtype == torch.float64:
        small = inv6[:4].detach().to(device).requires_grad_()
        assert torch.autograd.gradcheck(_sqrt_det, (small,), eps=1e-7, atol=1e-8, rtol=1e-5)


def _torch_weights(opacities, features, norm, valid, probabilistic, opacity_in_geometry):
    """What the weights step of ``stgs::splat_grid`` computes, in torch: dropped rows 0 (``geo`` 1 unless the
    opacity is in it)."""
    a = torch.where(valid, opacities, 0.0)
    f = torch.where(valid[:, None], features, 0.0)
    geo = a if opacity_in_geometry else 0 * a + 1  # (differentiable, with zero gradient)
    if not probabilistic:
        return a[:, None] * f, geo
    p = a * torch.where(valid, norm, 0.0) * (2 * math.pi) ** -1.5
    return torch.cat([p[:, None] * f, p[:, None], valid[:, None].to(p.dtype)], 1), geo


def test_finite_rows_against_torch(device, monkeypatch):
    """``stgs::finite_rows``: True where every value of a row of every tensor (1 to 5, any widths, 0 included)
    is finite; NaN, +-inf in each tensor and column; the output starts uninitialised."""
    from stgs_kernels.splat.custom_ops import _finite_rows

    _poison(monkeypatch)
    gen = torch.Generator().manual_seed(12)
    n = 300
    tensors = [torch.randn(n, w, generator=gen) for w in (3, 1, 18, 0, 7)]
    for t in tensors[:3] + tensors[4:]:
        rows = torch.randint(0, n, (40,), generator=gen)
        cols = torch.randint(0, t.shape[1], (40,), generator=gen)
        t[rows, cols] = torch.tensor([float("nan"), float("inf"), float("-inf"), 1e38])[torch.arange(40) % 4]
    for count in range(1, 6):
        got = _finite_rows([t.to(device) for t in tensors[:count]])
        want = torch.stack([torch.isfinite(t).all(1) for t in tensors[:count]]).all(0)
        assert got.dtype == torch.bool and torch.equal(got.cpu(), want), count
    assert 0 < int(want.sum()) < n
    with pytest.raises(ValueError, match="1 to 5"):
        _finite_rows([tensors[0].to(device)] * 6)


@pytest.mark.parametrize("per_thread", [None, 1, 2])
@pytest.mark.parametrize("probabilistic,opacity_in_geometry", [(False, False), (True, False), (True, True)])
def test_gaussian_weights_against_torch(device, monkeypatch, probabilistic, opacity_in_geometry, per_thread):
    """The weights step of ``stgs::splat_grid`` (which Gaussians count, the rows F, padded with zeros, and geometry
    opacities the splatting kernels read) and its backward against torch: Gaussians dropped by the caller's flags,
    by a NaN or inf in the opacity, features or normaliser, or in one of the extra tensors it checks (its output and
    gradients exactly 0, never NaN); with and without flags and extra tensors; every output and gradient buffer
    poisoned (the float64 gradcheck of the whole splat, ``test_gradcheck_float64``, covers its gradients too); the
    backward with the device's channels per thread and with 1 and 2 (the last block partial where C is odd)."""
    from stgs_kernels.splat import custom_ops as ops

    _poison(monkeypatch)
    gen = torch.Generator().manual_seed(13)
    for n, C, dtype, n_more, with_flags in [(1, 1, torch.float32, 0, False), (37, 18, torch.float32, 3, True),
                                            (260, 5, torch.float64, 2, False), (90, 3, torch.float32, 1, True)]:
        a = torch.rand(n, generator=gen, dtype=dtype)
        f = torch.randn(n, C, generator=gen, dtype=dtype)
        norm = torch.rand(n, generator=gen, dtype=dtype) * 10 if probabilistic else torch.empty(0, dtype=dtype)
        more = [torch.randn(n, w, generator=gen, dtype=dtype) for w in (3, 6, 1)[:n_more]]
        flags = torch.rand(n, generator=gen) > 0.1
        flags[0] = True
        kinds = torch.randint(0, 4 + n_more, (n,), generator=gen)  # what breaks a row, where it breaks
        broken = torch.rand(n, generator=gen) < 0.3
        broken[0] = False
        for i in broken.nonzero()[:, 0].tolist():
            k = int(kinds[i])
            bad_value = float("nan") if i % 2 else float("inf")
            if k == 0:
                a[i] = bad_value
            elif k == 1 or (k == 2 and not probabilistic):
                f[i, i % C] = -bad_value
            elif k == 2:
                norm[i] = bad_value
            elif k == 3:
                flags[i] = False
            else:
                more[k - 4][i, 0] = bad_value
        if not with_flags:
            flags = torch.ones(n, dtype=torch.bool)
        valid = flags & torch.isfinite(a) & torch.isfinite(f).all(1)
        for t in more:
            valid &= torch.isfinite(t).all(1)
        if probabilistic:
            valid &= torch.isfinite(norm)
        assert int(valid.sum()) > 0 and (n == 1 or int((~valid).sum()) > 0)
        ins = [t.to(device) for t in (a, f, norm)]
        given = flags.to(device) if with_flags else torch.empty(0, dtype=torch.bool, device=device)
        w, geo, got_valid = ops._gaussian_weights(ins[0], ins[1], ins[2], given, [t.to(device) for t in more],
                                                  probabilistic, opacity_in_geometry)
        assert torch.equal(got_valid.cpu(), valid)
        ref_ins = [t.clone().requires_grad_() for t in (a, f, norm)]
        w_want, geo_want = _torch_weights(*ref_ins, valid, probabilistic, opacity_in_geometry)
        # the rows come padded with zeros to whole blocks of the summing kernels (every padding element stored)
        w_want = torch.nn.functional.pad(w_want, (0, ops.weight_width(w_want.shape[1]) - w_want.shape[1]))
        tol = 1e-6 if dtype == torch.float32 else 1e-12
        assert_close(w, w_want.detach(), rtol=tol, atol=tol, what="weights")
        assert_close(geo, geo_want.detach(), rtol=tol, atol=tol, what="geo")
        gw = torch.randn(w.shape, generator=gen, dtype=dtype)
        gg = torch.randn(geo.shape, generator=gen, dtype=dtype)
        row_channels = per_thread if per_thread is not None else 0 if device.type == "cpu" else 1
        grads = ops._gaussian_weights_backward(gw.to(device), gg.to(device), *ins, got_valid, probabilistic,
                                               opacity_in_geometry, row_channels)
        grads_want = torch.autograd.grad([w_want, geo_want], ref_ins, [gw, gg], allow_unused=True)
        for name, g, want in zip(["opacities", "features", "norm"], grads, grads_want):
            if want is None:  # additive: norm is not read
                assert (g == 0).all(), name
                continue
            want = torch.nan_to_num(want, nan=0.0)  # torch's where passes NaN only to the branch not taken
            assert torch.isfinite(g).all(), name
            assert_close(g, want, rtol=tol, atol=tol, what=f"grad {name}")
            assert (g[~valid.to(device)] == 0).all(), f"grad {name} of dropped rows"
    small = [t.to(device) for t in (torch.rand(6, dtype=torch.float64), torch.randn(6, 3, dtype=torch.float64),
                                     torch.rand(6, dtype=torch.float64))]
    with pytest.raises(ValueError, match="at most 3"):
        ops._gaussian_weights(*small, torch.ones(6, dtype=torch.bool, device=device), [small[1]] * 4,
                              probabilistic, False)


def test_inverse_covariance_and_support_rows_all_written(device, monkeypatch):
    """Kernel outputs start poisoned (NaN, -7) inside the op; every row must come back equal to the reference."""
    _poison(monkeypatch)
    m, s, r, a, f = random_gaussians(1, 257, 1, ODD, device)
    n = 257
    inv = gaussian_covariance(m.detach().reshape(n, 3), s.detach().reshape(n, 3), r.detach().reshape(n, 4), 1e-4,
                              False, False)[1]
    assert_close(inv, ref.inverse_covariance(s.detach().double().cpu(), r.detach().double().cpu()).reshape(n, 6),
                 rtol=1e-5, atol=1e-4, what="inverse covariance")  # entries reach 1 / 0.1^2 = 100 (float32)
    radius = s.detach().amax(-1).reshape(n)
    valid = torch.ones(n, dtype=torch.bool, device=device)
    lo, size = ref.support_boxes(m.detach().reshape(n, 3).cpu(), inv.cpu(), radius.cpu(), ODD, "cube", 3.0)
    # the cube radius as one column, or as the three scales whose largest the kernel takes
    for radii in (radius[:, None], s.detach().reshape(n, 3)):
        box, got_chunks = _splat_support(m.detach().reshape(n, 3), inv, radii, valid, 1, 3.0, 1, list(ODD.origin),
                                         ODD.voxel_size, list(ODD.shape), 7)
        assert torch.equal(box[:, :3].long().cpu() * (size > 0), lo * (size > 0))
        assert torch.equal(box[:, 3:].long().cpu(), size)
        chunks = (size.prod(-1) + 6) // 7
        assert torch.equal(got_chunks.cpu(), chunks)


def test_empty_and_outside(device):
    # K = 0
    ins = random_gaussians(2, 0, 3, SMALL, device)
    out = splat_gaussians(*ins, SMALL)
    assert out.shape == (2, 3, 16, 12, 8) and (out == 0).all()
    occ, sem = splat_gaussians(*ins, SMALL, mode="probabilistic")
    assert (occ == 0).all() and torch.allclose(sem, torch.full_like(sem, 1 / 3))
    out.sum().backward()
    assert ins[0].grad.shape == (2, 0, 3)
    # a Gaussian far outside the grid contributes nothing; one straddling a face contributes its inside part
    m = torch.tensor([[[100.0, 0.0, 0.0], [-4.0, 0.0, 0.0]]], device=device)
    s = torch.full((1, 2, 3), 0.5, device=device)
    r = torch.tensor([[[1.0, 0, 0, 0]] * 2], device=device)
    a = torch.ones(1, 2, device=device)
    f = torch.ones(1, 2, 1, device=device)
    out = splat_gaussians(m, s, r, a, f, SMALL)
    expected = ref.splat_gaussians(m.cpu(), s.cpu(), r.cpu(), a.cpu(), f.cpu(), SMALL)
    assert_close(out, expected, rtol=1e-5, atol=1e-6)
    assert out.sum() > 0
    assert out[0, 0, 8:].abs().max() == 0  # the far Gaussian and the edge one reach nowhere near x >= 0


def test_batches_are_independent(device):
    ins = random_gaussians(3, 25, 4, SMALL, device)
    full = splat_gaussians(*ins, SMALL)
    for b in range(3):
        single = splat_gaussians(*[t[b:b + 1] for t in ins], SMALL)
        assert_close(full[b:b + 1], single.detach(), rtol=1e-6, atol=1e-6, what=f"batch {b}")


def test_non_contiguous_and_half_inputs(device):
    m, s, r, a, f = random_gaussians(2, 30, 6, SMALL, device)
    expected = splat_gaussians(m, s, r, a, f, SMALL).detach()
    # views with odd strides holding the same values
    mt = m.detach().transpose(0, 1).contiguous().transpose(0, 1)
    ft = torch.stack([f.detach(), -f.detach()], -1).flatten(-2)[..., ::2]
    assert not mt.is_contiguous() and not ft.is_contiguous()
    assert_close(splat_gaussians(mt, s, r, a[..., None], ft, SMALL), expected, rtol=1e-6, atol=1e-6)
    half = splat_gaussians(m.half(), s.half(), r.half(), a.half(), f.half(), SMALL)
    assert half.dtype == torch.float16  # the features' dtype: sums in float32, rounded once
    want = ref.splat_gaussians(*[t.detach().half().double().cpu() for t in (m, s, r, a, f)], SMALL)
    assert_close(half, want, rtol=2.0 ** -11 + 1e-4, atol=1e-5)


def test_bad_values_are_dropped_or_clamped(device):
    m, s, r, a, f = [t.detach() for t in random_gaussians(1, 6, 3, SMALL, device)]
    m[0, 0, 1] = float("nan")
    f[0, 1, 2] = float("inf")
    a[0, 2] = float("nan")
    s[0, 3] = torch.tensor([0.0, -1.0, 0.3])  # clamped to min_scale
    r[0, 4] = 0.0  # identity rotation
    ins = [t.requires_grad_() for t in (m, s, r, a, f)]
    for mode in MODES:
        out = splat_gaussians(*ins, SMALL, mode=mode)
        for o in as_tuple(out):
            assert torch.isfinite(o).all()
        expected = ref.splat_gaussians(*[t.detach().double().cpu() for t in ins], SMALL, mode=mode)
        assert_close(out, expected, rtol=1e-4, atol=1e-5, what=mode)
        grads = torch.autograd.grad(weighted_sum(out), ins)
        for g in grads:
            assert torch.isfinite(g).all()
        for g in grads:
            assert (g[0, :3] == 0).all(), "dropped Gaussians must get zero gradient"
    # the dropped Gaussians contribute exactly nothing
    keep = [3, 4, 5]
    alone = splat_gaussians(*[t.detach()[:, keep] for t in ins], SMALL)
    assert_close(splat_gaussians(*ins, SMALL), alone, rtol=1e-6, atol=1e-6)
    # a non positive-definite inverse covariance is dropped too
    inv = torch.eye(3, device=device).repeat(1, 2, 1, 1)
    inv[0, 0, 2, 2] = -1.0
    out = splat_gaussians_cov(m[:, 4:6].contiguous(), inv, a[:, 4:6].detach(), f[:, 4:6].detach(), SMALL)
    alone = splat_gaussians_cov(m[:, 5:6].contiguous(), inv[:, 1:], a[:, 5:6].detach(), f[:, 5:6].detach(), SMALL)
    assert torch.isfinite(out).all() and torch.equal(out, alone)


@pytest.mark.parametrize("support", SUPPORTS)
def test_cov_entry_drops_bad_values(device, support):
    """The cov entry drops a Gaussian with any non-finite mean, inverse covariance entry, opacity, feature or
    max scale: finite outputs equal to the good Gaussians' alone, and zero (finite) gradients for the dropped."""
    m, s, r, a, f = [t.detach() for t in random_gaussians(1, 8, 3, SMALL, device)]
    inv = ref.inverse_covariance(s, r).detach()
    ms = s.amax(-1)
    m[0, 0, 1] = float("nan")
    inv[0, 1, 3] = float("inf")
    a[0, 2] = float("nan")
    f[0, 3, 2] = float("-inf")
    ms[0, 4] = float("nan")
    ins = [t.requires_grad_() for t in (m, inv, a, f)]
    keep = [5, 6, 7]
    for mode in MODES:
        out = splat_gaussians_cov(*ins, SMALL, mode=mode, support=support, max_scales=ms)
        alone = splat_gaussians_cov(*[t.detach()[:, keep] for t in ins], SMALL, mode=mode, support=support,
                                    max_scales=ms[:, keep])
        for o, w in zip(as_tuple(out), as_tuple(alone)):
            assert torch.isfinite(o).all()
            assert_close(o, w, rtol=1e-6, atol=1e-6, what=mode)
        grads = torch.autograd.grad(weighted_sum(out), ins)
        for g in grads:
            assert torch.isfinite(g).all()
            assert (g[0, :5] == 0).all(), "dropped Gaussians must get zero gradient"
            assert g[0, 5:].abs().sum() > 0


def test_huge_gaussians_and_many_gaussians_fit(device):
    grid = GridSpec.from_pc_range([-50, -50, -5, 50, 50, 3], 0.5)
    # three 10 m Gaussians each cover the whole grid (640,000 voxels per box)
    m = torch.tensor([[[0.0, 0.0, 0.0], [30.0, -20.0, 1.0], [-49.0, 49.0, -4.0]]], device=device)
    s = torch.full((1, 3, 3), 10.0, device=device)
    r = torch.tensor([[[1.0, 0.2, 0.0, 0.1]] * 3], device=device)
    a = torch.full((1, 3), 0.5, device=device)
    f = torch.randn(1, 3, 2, device=device)
    out = splat_gaussians(m, s, r, a, f, grid)
    expected = ref.splat_gaussians(m.cpu().double(), s.cpu().double(), r.cpu().double(), a.cpu().double(),
                                   f.cpu().double(), grid)
    assert_close(out, expected, rtol=1e-4, atol=1e-5, what="huge")


@pytest.mark.slow
def test_k144000(device):
    grid = GridSpec.from_pc_range([-50, -50, -5, 50, 50, 3], 0.5)
    ins = [t.detach() for t in random_gaussians(1, 144_000, 2, grid, device, scale=(0.08, 0.32), seed=3)]
    # sigma = 5 keeps one-ulp differences in where a support face falls below tolerance (see above)
    out = splat_gaussians(*ins, grid, sigma=5.0)
    expected = ref.splat_gaussians(*[t.double().cpu() for t in ins], grid, sigma=5.0)
    assert_close(out, expected, rtol=1e-4, atol=1e-4, what="K=144000")


def test_cpu_and_cuda_agree():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    grid = GridSpec.from_pc_range([-20, -20, -5, 20, 20, 3], 0.5)
    ins = random_gaussians(2, 2000, 18, grid, "cpu", scale=(0.08, 0.64), seed=5)
    for mode in MODES:
        cpu = splat_gaussians(*ins, grid, mode=mode)
        gc = torch.autograd.grad(weighted_sum(cpu), ins)
        ins_c = [t.detach().cuda().requires_grad_() for t in ins]
        cuda = splat_gaussians(*ins_c, grid, mode=mode)
        gg = torch.autograd.grad(weighted_sum(cuda), ins_c)
        assert_close(cuda, tuple(c.detach() for c in as_tuple(cpu)), rtol=1e-4, atol=1e-5, what=mode)
        for a, b in zip(gg, gc):
            assert ((a.cpu() - b).norm() / b.norm()) < 1e-4


def test_torch_compile_and_opcheck(device):
    ins = [t.detach() for t in random_gaussians(1, 20, 3, SMALL, device)]

    def fn(m, s, r, a, f):
        return splat_gaussians(m, s, r, a, f, SMALL, mode="additive").sum(1)

    eager = fn(*ins)
    compiled = torch.compile(fn, backend="aot_eager", fullgraph=True)(*ins)
    assert_close(compiled, eager, rtol=1e-6, atol=1e-6)


# one bad argument per case (the rest valid): the error type and the word its message must name
BAD_SPLAT_INPUTS = {
    "means rank": (lambda m, s, r, a, f: ((m[0], s, r, a, f, SMALL), {}), ValueError, "means"),
    "scales width": (lambda m, s, r, a, f: ((m, s[..., :2], r, a, f, SMALL), {}), ValueError, "scales"),
    "rotations width": (lambda m, s, r, a, f: ((m, s, r[..., :3], a, f, SMALL), {}), ValueError, "rotations"),
    "opacities batch": (lambda m, s, r, a, f: ((m, s, r, a[:1], f, SMALL), {}), ValueError, "opacities"),
    "features count": (lambda m, s, r, a, f: ((m, s, r, a, f[:, :4], SMALL), {}), ValueError, "features"),
    "no channel": (lambda m, s, r, a, f: ((m, s, r, a, f[..., :0], SMALL), {}), ValueError, "features"),
    "integer means": (lambda m, s, r, a, f: ((m.long(), s, r, a, f, SMALL), {}), TypeError, "means"),
    "integer features": (lambda m, s, r, a, f: ((m, s, r, a, f.int(), SMALL), {}), TypeError, "features"),
    "list means": (lambda m, s, r, a, f: ((m.tolist(), s, r, a, f, SMALL), {}), TypeError, "means"),
    "grid tuple": (lambda m, s, r, a, f: ((m, s, r, a, f, (200, 200, 16)), {}), TypeError, "grid"),
    "mode": (lambda m, s, r, a, f: ((m, s, r, a, f, SMALL), {"mode": "max"}), ValueError, "mode"),
    "support": (lambda m, s, r, a, f: ((m, s, r, a, f, SMALL), {"support": "sphere"}), ValueError, "support"),
    "sigma zero": (lambda m, s, r, a, f: ((m, s, r, a, f, SMALL), {"sigma": 0.0}), ValueError, "sigma"),
    "sigma nan": (lambda m, s, r, a, f: ((m, s, r, a, f, SMALL), {"sigma": float("nan")}), ValueError, "sigma"),
    "min_scale": (lambda m, s, r, a, f: ((m, s, r, a, f, SMALL), {"min_scale": 0.0}), ValueError, "min_scale"),
    "min_cube_radius": (lambda m, s, r, a, f: ((m, s, r, a, f, SMALL), {"min_cube_radius": -1}), ValueError,
                        "min_cube_radius"),
    "algorithm": (lambda m, s, r, a, f: ((m, s, r, a, f, SMALL), {"algorithm": "atomic"}), ValueError, "algorithm"),
    **{f"chunk_size {v!r}": (lambda m, s, r, a, f, v=v: ((m, s, r, a, f, SMALL), {"chunk_size": v}), ValueError,
                             "chunk_size") for v in (0, -3, 2 ** 31, 2 ** 40, 2 ** 20 + 1, 7.5, True, "8")},
}


@pytest.mark.parametrize("case", list(BAD_SPLAT_INPUTS))
def test_bad_input_raises_clear_errors(device, case):
    make, err, word = BAD_SPLAT_INPUTS[case]
    args, kw = make(*[t.detach() for t in random_gaussians(2, 5, 3, SMALL, device)])
    with pytest.raises(err, match=word):
        splat_gaussians(*args, **kw)


@pytest.mark.parametrize("shape", [(2, 5, 3, 4), (2, 5, 5)])
def test_bad_inverse_covariance_shape_is_named(device, shape):
    m, s, r, a, f = [t.detach() for t in random_gaussians(2, 5, 3, SMALL, device)]
    with pytest.raises(ValueError, match="inv_cov"):
        splat_gaussians_cov(m, torch.zeros(shape, device=device), a, f, SMALL)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a second device")
def test_inputs_on_two_devices_are_named(device):
    m, s, r, a, f = [t.detach() for t in random_gaussians(2, 5, 3, SMALL, device)]
    other = "cpu" if device.type == "cuda" else "cuda"
    with pytest.raises(ValueError, match="features"):
        splat_gaussians(m, s, r, a, f.to(other), SMALL)


@pytest.mark.parametrize("kwargs,word", [
    (dict(origin=(0, 0), voxel_size=0.5, shape=(2, 2, 2)), "origin"),
    (dict(origin=(0, 0, 0), voxel_size=0.0, shape=(2, 2, 2)), "voxel_size"),
    (dict(origin=(0, 0, 0), voxel_size=-1.0, shape=(2, 2, 2)), "voxel_size"),
    (dict(origin=(0, 0, 0), voxel_size=0.5, shape=(2, 0, 2)), "shape"),
    (dict(origin=(0, 0, 0), voxel_size=0.5, shape=(2, 2)), "shape"),
    (dict(origin=(0, 0, 0), voxel_size=0.5, shape=(2, 2.5, 2)), "shape"),
    (dict(origin=(0, float("inf"), 0), voxel_size=0.5, shape=(2, 2, 2)), "origin"),
    (dict(origin=(0, 0, 0), voxel_size=0.5, shape=(2, 2 ** 31 + 5, 2)), "at most"),
])
def test_gridspec_rejects_bad_grids(kwargs, word):
    with pytest.raises(ValueError, match=word):
        GridSpec(**kwargs)


def test_gridspec_from_pc_range_and_centers():
    g = GridSpec.from_pc_range([-50, -50, -5, 50, 50, 3], 0.5)
    assert g.shape == (200, 200, 16) and g.origin == (-50.0, -50.0, -5.0) and g.num_voxels == 640_000
    c = g.centers()
    assert c.shape == (200, 200, 16, 3)
    assert torch.allclose(c[0, 0, 0], torch.tensor([-49.75, -49.75, -4.75]))
    assert torch.allclose(c[199, 3, 15], torch.tensor([49.75, -48.25, 2.75]))
    with pytest.raises(ValueError, match="whole number"):
        GridSpec.from_pc_range([0, 0, 0, 1, 1, 1.2], 0.5)
    assert g.pc_range == (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)


def test_additive_value_by_hand(device):
    """One axis-aligned Gaussian at a voxel centre: its value there is a * c, one voxel over a * c * e^-2."""
    grid = GridSpec(origin=(0.0, 0.0, 0.0), voxel_size=1.0, shape=(5, 5, 5))
    m = torch.tensor([[[2.5, 2.5, 2.5]]], device=device)
    s = torch.tensor([[[0.5, 1.0, 2.0]]], device=device)
    r = torch.tensor([[[1.0, 0.0, 0.0, 0.0]]], device=device)
    a = torch.tensor([[0.8]], device=device)
    f = torch.tensor([[[2.0]]], device=device)
    out = splat_gaussians(m, s, r, a, f, grid)[0, 0]
    assert math.isclose(out[2, 2, 2].item(), 1.6, rel_tol=1e-6)
    assert math.isclose(out[3, 2, 2].item(), 1.6 * math.exp(-0.5 * 4), rel_tol=1e-5)
    assert math.isclose(out[2, 2, 4].item(), 1.6 * math.exp(-0.5 * (2.0 / 2.0) ** 2), rel_tol=1e-5)
    # 3 sigma along x is 1.5 m: voxels 1..3 are inside, 0 and 4 outside
    assert out[0, 2, 2] == 0 and out[4, 2, 2] == 0 and out[1, 2, 2] > 0


def test_gradcheck_opacity_in_geometry(device):
    """The geometry-opacity gradient (log-transmittance through o = a) only runs with this option."""
    grid = GridSpec(origin=(-1.5, -1.5, -1.0), voxel_size=0.5, shape=(6, 6, 4))
    ins = random_gaussians(1, 4, 2, grid, device, dtype=torch.float64, scale=(0.3, 0.8), margin=0.0)

    def fn(*args):
        return splat_gaussians(*args, grid, mode="probabilistic", opacity_in_geometry=True, extras=True)

    assert torch.autograd.gradcheck(fn, ins, eps=1e-6, atol=1e-6, rtol=1e-4)


# ----------------------------------------------------------------------------------------------------
# the gathering forward (algorithm="gather")

# 5 x 4 x 4 tiles of 4 voxels, the last ones partial: more than the 27 tiles a binned Gaussian may meet on the GPU
TILED = GridSpec(origin=(1.3, -2.1, 0.4), voxel_size=0.37, shape=(17, 14, 13))
# 11 x 10 x 6 tiles: more than the 125 a binned Gaussian may meet on the CPU
WIDE_TILED = GridSpec(origin=(-7.0, -6.5, -4.0), voxel_size=0.37, shape=(41, 38, 22))


def _bin_as_the_gpu(plan_variant, grid, device):
    """The GPU bins at most 27 tiles a Gaussian here (its bound for many Gaussians: these few would get 1024) and,
    on the CPU, so do TILED's Gaussians (the CPU's own bound, 125, would bin them all), so that the cases mix
    binned and scattered Gaussians on either device."""
    from stgs_kernels.splat.plan import GATHER_MAX_TILES

    if device.type != "cpu" or grid is TILED:
        plan_variant(max_tiles=GATHER_MAX_TILES)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("support", SUPPORTS)
@pytest.mark.parametrize("B,K,C,grid,scale", [(1, 1, 1, SMALL, (0.1, 0.7)), (2, 37, 5, SMALL, (0.1, 0.7)),
                                              (3, 120, 18, ODD, (0.05, 1.2)), (2, 60, 9, TILED, (0.05, 1.0)),
                                              (1, 30, 47, ODD, (0.1, 0.7)), (1, 40, 6, WIDE_TILED, (0.05, 2.0))])
def test_gather_matches_reference(device, monkeypatch, mode, support, B, K, C, grid, scale, plan_variant):
    # TILED mixes binned Gaussians with ones whose box meets more than 27 tiles (scattered on top), WIDE_TILED
    # with ones past 125 (the CPU's bound); ODD's and the tiled grids' axes are no multiple of the tile (partial
    # tiles); C covers one block of 4 channels, one of 20 and several of 24 (47, the last one partial)
    _bin_as_the_gpu(plan_variant, grid, device)
    ins = random_gaussians(B, K, C, grid, device, scale=scale, seed=K)
    out = splat_gaussians(*ins, grid, mode=mode, support=support, algorithm="gather")
    expected = ref.splat_gaussians(*[t.double().cpu() for t in ins], grid, mode=mode, support=support)
    # the probabilistic semantics of many overlapping Gaussians (cube supports; WIDE_TILED's 2 m scales) are
    # ratios of float32 sums, off the float64 reference by up to ~3e-5 whether gathered or scattered
    wide = support == "cube" or grid is WIDE_TILED
    atol = 1e-4 if mode == "probabilistic" and wide else 1e-5
    assert_close(out, expected, rtol=1e-4, atol=atol, what=f"gather {mode}/{support}")


def _tiles_of_boxes(box: torch.Tensor, tile: int, per_batch: int, tiles_axis) -> list:
    """Pure torch: the sorted tile ids each box ``[N, 6]`` meets (empty for an empty box)."""
    ntx, nty, ntz = tiles_axis
    out = []
    for n, (x0, y0, z0, sx, sy, sz) in enumerate(box.tolist()):
        if min(sx, sy, sz) <= 0:
            out.append([])
            continue
        base = (n // per_batch) * ntx * nty * ntz
        out.append(sorted(base + (tx * nty + ty) * ntz + tz
                          for tx in range(x0 // tile, (x0 + sx - 1) // tile + 1)
                          for ty in range(y0 // tile, (y0 + sy - 1) // tile + 1)
                          for tz in range(z0 // tile, (z0 + sz - 1) // tile + 1)))
    return out


@pytest.mark.parametrize("grid,scale", [(TILED, (0.05, 1.0)), (WIDE_TILED, (0.05, 2.0))], ids=["tiled", "wide"])
def test_gather_bins_every_gaussian_in_the_tiles_its_box_meets(device, monkeypatch, grid, scale, plan_variant):
    from stgs_kernels.splat import custom_ops as ops

    _bin_as_the_gpu(plan_variant, grid, device)
    B, K = 2, 80
    m, s, r, a, f = [t.detach() for t in random_gaussians(B, K, 3, grid, device, scale=scale, seed=11)]
    seen = {}
    real = ops._gather

    def spy(*args):
        lin, log_t, chunk_end, scatter_end = real(*args)
        seen["args"], seen["chunk_end"], seen["scatter_end"] = args, chunk_end, scatter_end
        return lin, log_t, chunk_end, scatter_end

    monkeypatch.setattr(ops, "_gather", spy)
    splat_gaussians(m, s, r, a, f, grid, algorithm="gather")
    means, inv_cov, feats, geo, box, chunks, batch, grid_arg, shape, with_log, tile, max_tiles, _ = seen["args"]
    assert torch.equal(seen["chunk_end"], torch.cumsum(chunks, 0))
    tiles_axis = [-(-n // tile) for n in shape]
    want = _tiles_of_boxes(box.cpu(), tile, K, tiles_axis)
    binned = [len(t) <= max_tiles for t in want]
    assert any(binned) and not all(binned), "the case must bin some Gaussians and scatter others"
    # rebuild the lists the kernels filled, and each Gaussian's chunks left to the scatter
    n_tiles = B * tiles_axis[0] * tiles_axis[1] * tiles_axis[2]
    count = torch.zeros(n_tiles, dtype=torch.int32, device=box.device)
    large = torch.empty(B * K, dtype=torch.int64, device=box.device)
    from stgs_kernels import _warp
    from stgs_kernels.splat import gather_kernels as G

    binning = [box, chunks, int(K), grid_arg, int(tile), int(max_tiles)]
    bins = _warp.concrete_kernel(G.tile_bins_kernel, means.dtype)
    lists = torch.full((B * K * max_tiles,), -7, dtype=torch.int32, device=box.device)
    cursor = torch.zeros_like(count)
    _warp.launch(bins, B * K, [*binning, 0, count, count, cursor, large, lists], like=box)
    assert (lists == -7).all() and (cursor == 0).all(), "the count pass wrote what only the fill pass may"
    end = torch.cumsum(count, 0, dtype=torch.int32)
    _warp.launch(bins, B * K, [*binning, 1, count, end, cursor, large, lists], like=box)
    count, end, lists, large = count.cpu(), end.cpu(), lists.cpu(), large.cpu()
    got = [[] for _ in range(B * K)]
    for t in range(n_tiles):
        for k in range(int(end[t] - count[t]), int(end[t])):
            got[int(lists[k])].append(t)
    assert (lists[int(end[-1]):] == -7).all(), "written past the lists' total"
    chunks = chunks.cpu()
    for n in range(B * K):
        if binned[n]:
            assert sorted(got[n]) == want[n], f"Gaussian {n}"
            assert large[n] == 0
        else:
            assert got[n] == [] and large[n] == chunks[n] > 0, f"Gaussian {n}"
    assert torch.equal(seen["scatter_end"].cpu(), torch.cumsum(large, 0))


@pytest.mark.parametrize("mode", MODES)
def test_gather_writes_every_output_element(device, monkeypatch, mode):
    from stgs_kernels.splat import custom_ops as ops

    monkeypatch.setattr(ops, "_empty", lambda like, *shape: like.new_full(shape, float("nan")))
    # one Gaussian in a corner: most tiles have empty lists, and their voxels must still be stored (zeros)
    ins = random_gaussians(2, 3, 6, ODD, device, scale=(0.1, 0.4), seed=2)
    out = splat_gaussians(*ins, ODD, mode=mode, algorithm="gather")
    expected = ref.splat_gaussians(*[t.double().cpu() for t in ins], ODD, mode=mode)
    assert_close(out, expected, rtol=1e-4, atol=1e-5, what="poisoned gather")


@pytest.mark.parametrize("per_thread", [None, 1, 2])
def test_probabilistic_finish_writes_every_element(device, monkeypatch, per_thread, plan_variant):
    """The probabilistic outputs and their gradients come from one kernel each way that stores every element:
    with the op's buffers poisoned (NaN), values and gradients still match the float64 reference, on a grid
    mostly empty (the uniform fallback) and with a few Gaussians overlapping; the finishing kernel with the
    device's channels per thread and with 1 and 2 of the 5 (the last block partial)."""
    from stgs_kernels.splat import custom_ops as ops

    monkeypatch.setattr(ops, "_empty", lambda like, *shape: like.new_full(shape, float("nan")))
    if per_thread is not None:
        plan_variant(row_channels=per_thread)
    ins = random_gaussians(2, 4, 5, ODD, device, scale=(0.2, 0.6), seed=3)
    out = splat_gaussians(*ins, ODD, mode="probabilistic", extras=True)
    ref_ins = [t.detach().double().cpu().requires_grad_() for t in ins]
    want = ref.splat_gaussians(*ref_ins, ODD, mode="probabilistic", extras=True)
    assert_close(out, tuple(w.detach() for w in want), rtol=1e-4, atol=1e-5, what="poisoned finish")
    grads = torch.autograd.grad(weighted_sum(out), ins)
    grads_want = torch.autograd.grad(weighted_sum(want), ref_ins)
    for name, g, w in zip(["means", "scales", "rotations", "opacities", "features"], grads, grads_want):
        assert torch.isfinite(g).all(), name
        rel = (g.double().cpu() - w).norm() / w.norm()  # float32 against float64: round-off only
        assert rel < 1e-4, f"grad {name}: relative error {rel:.2e}"


@pytest.mark.parametrize("per_thread", [None, 1, 3])
def test_fallback_semantics(device, monkeypatch, per_thread, plan_variant):
    """``fallback_semantics`` fills the voxels no Gaussian counts in (most of a grid with a few Gaussians), through
    both entries and both algorithms, values and gradients against the reference (the op's buffers poisoned; the
    finishing kernel with the device's, 1 and 3 of the 4 channels per thread); bad values of it are refused."""
    from stgs_kernels.splat import custom_ops as ops

    monkeypatch.setattr(ops, "_empty", lambda like, *shape: like.new_full(shape, float("nan")))
    if per_thread is not None:
        plan_variant(row_channels=per_thread)
    ins = random_gaussians(2, 5, 4, ODD, device, scale=(0.2, 0.6), seed=5)
    row = torch.tensor([0.25, 0.5, -1.0, 3.0], device=device)
    ref_ins = [t.detach().double().cpu().requires_grad_() for t in ins]
    want = ref.splat_gaussians(*ref_ins, ODD, mode="probabilistic", support="cube", fallback_semantics=row.cpu())
    assert (want[1].detach() == 3.0).any(), "the grid must hold fallback voxels"
    grads_want = torch.autograd.grad(weighted_sum(want), ref_ins)
    for algorithm in ("scatter", "gather"):
        out = splat_gaussians(*ins, ODD, mode="probabilistic", support="cube", fallback_semantics=row,
                              algorithm=algorithm)
        assert_close(out, tuple(w.detach() for w in want), rtol=1e-4, atol=1e-5, what=algorithm)
        grads = torch.autograd.grad(weighted_sum(out), ins)
        for name, g, w in zip(["means", "scales", "rotations", "opacities", "features"], grads, grads_want):
            rel = (g.double().cpu() - w).norm() / w.norm()
            assert rel < 1e-4, f"{algorithm} grad {name}: relative error {rel:.2e}"
    m, s, r, a, f = [t.detach() for t in ins]
    inv = ref.inverse_covariance(s, r)
    got = splat_gaussians_cov(m, inv, a, f, ODD, mode="probabilistic", fallback_semantics=row.double())
    want = ref.splat_gaussians_cov(*[t.double().cpu() for t in (m, inv, a, f)], ODD, mode="probabilistic",
                                   fallback_semantics=row.cpu())
    assert_close(got, want, rtol=1e-4, atol=1e-5, what="cov entry")
    for bad, kw, word in [(row[:3], {}, "shape"), (row[None], {}, "shape"),
                          (row, {"mode": "additive"}, "probabilistic"), (row.long(), {}, "fallback_semantics")]:
        with pytest.raises((ValueError, TypeError), match=word):
            splat_gaussians(*ins, ODD, **{"mode": "probabilistic", **kw}, fallback_semantics=bad)


@pytest.mark.parametrize("mode", MODES)
def test_gather_and_scatter_agree_with_gradients(device, mode):
    grid = GridSpec.from_pc_range([-20, -20, -5, 20, 20, 3], 0.5)
    ins = random_gaussians(1, 3000, 18, grid, device, scale=(0.08, 0.9), seed=4)
    outs, grads = [], []
    for algorithm in ("scatter", "gather"):
        out = splat_gaussians(*ins, grid, mode=mode, support="cube", algorithm=algorithm)
        outs.append(as_tuple(out))
        grads.append(torch.autograd.grad(weighted_sum(out), ins))
    assert_close(outs[1], tuple(o.detach() for o in outs[0]), rtol=1e-4, atol=1e-5, what="gather vs scatter")
    for name, g, e in zip(["means", "scales", "rotations", "opacities", "features"], grads[1], grads[0]):
        rel = (g - e).norm() / e.norm()
        assert rel < 1e-4, f"grad {name}: relative error {rel:.2e}"


def test_gather_gradcheck_float64(device):
    grid = GridSpec(origin=(-1.5, -1.5, -1.0), voxel_size=0.5, shape=(6, 6, 5))
    ins = random_gaussians(2, 3, 2, grid, device, dtype=torch.float64, scale=(0.3, 0.8), margin=0.0)

    def fn(*args):
        return splat_gaussians(*args, grid, mode="probabilistic", support="cube", algorithm="gather")

    assert torch.autograd.gradcheck(fn, ins, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gather_falls_back_to_scatter_past_int32():
    from stgs_kernels.splat.plan import GATHER_MAX_TILES, GATHER_MAX_TILES_CPU, GATHER_TILE, forward_tiles

    def tiles(algorithm, device, gaussians, grid, batch, threads=2):
        return forward_tiles(algorithm, device, threads, gaussians, grid.shape, batch, 18)

    small = GridSpec((0.0, 0.0, 0.0), 0.5, (200, 200, 16))
    assert tiles("gather", "cpu", 25_600, small, 1) == (GATHER_TILE, GATHER_MAX_TILES_CPU)
    assert tiles("auto", "cpu", 25_600, small, 1, threads=1) == (0, 0)  # one CPU thread scatters
    assert tiles("auto", "cpu", 25_600, small, 1) == (GATHER_TILE, GATHER_MAX_TILES_CPU)
    # other devices (the GPU's; meta here): as many tiles as the lists' budget allows, at least 27
    assert tiles("auto", "meta", 25_600, small, 1) == (GATHER_TILE, 2 ** 24 // 25_600)
    assert tiles("auto", "cuda", 51_200, small, 2) == (GATHER_TILE, 2 ** 24 // 51_200)
    assert tiles("scatter", "cpu", 25_600, small, 1) == (0, 0)
    huge = GridSpec((0.0, 0.0, 0.0), 0.5, (4096, 4096, 128))  # 2^31 voxels, one thread each
    assert tiles("gather", "cpu", 25_600, huge, 1) == (0, 0)
    assert tiles("gather", "cpu", 2 ** 31 // GATHER_MAX_TILES_CPU + 1, small, 1) == (0, 0)
    # the lists hold every batch's Gaussians: their entries count against int32 together
    assert tiles("gather", "cpu", 2 * (2 ** 30 // GATHER_MAX_TILES_CPU + 1), small, 2) == (0, 0)
    assert tiles("gather", "cpu", 2 * (2 ** 30 // GATHER_MAX_TILES_CPU - 1), small, 2) == \
        (GATHER_TILE, GATHER_MAX_TILES_CPU)
    assert tiles("gather", "cuda", 2 ** 31 // GATHER_MAX_TILES_CPU + 1, small, 1) == (GATHER_TILE, GATHER_MAX_TILES)
    assert tiles("gather", "cuda", 2 ** 31 // GATHER_MAX_TILES + 1, small, 1) == (0, 0)


def test_gather_bound_on_the_gpu_follows_the_lists_budget():
    from stgs_kernels.splat.plan import (
        GATHER_LIST_ENTRIES,
        GATHER_MAX_TILES,
        GATHER_MAX_TILES_CPU,
        GATHER_MAX_TILES_CUDA,
        gather_max_tiles,
    )

    assert gather_max_tiles("cpu", 10) == gather_max_tiles("cpu", 10 ** 7) == GATHER_MAX_TILES_CPU
    assert gather_max_tiles("cuda", 0) == gather_max_tiles("cuda", 1) == GATHER_MAX_TILES_CUDA
    for k in (25_600, 144_000, 200_000):
        m = gather_max_tiles("cuda", k)
        assert GATHER_MAX_TILES <= m <= GATHER_MAX_TILES_CUDA
        assert k * m <= max(GATHER_LIST_ENTRIES, k * GATHER_MAX_TILES)  # the lists stay in budget, or at the floor
        assert m == GATHER_MAX_TILES or k * (m + 1) > GATHER_LIST_ENTRIES  # and use it
    assert gather_max_tiles("cuda", 10 ** 7) == GATHER_MAX_TILES  # many Gaussians: the floor


@pytest.mark.parametrize("wide", [False, True])
@pytest.mark.parametrize("algorithm", ["scatter", "gather"])
def test_gpu_paths_on_the_cpu(monkeypatch, algorithm, wide, plan_variant):
    # the CUDA paths run by the CPU backend, so that every CI run checks their indexing: the scatter's thread
    # per (chunk, channel) (C = 5 channels, and 40 > 32 so that a thread takes two), the backward's separate
    # feature-gradient kernel or (wide) its one-pass kernel (20 channels in the probabilistic mode with C = 18;
    # 42 > 24 falls back to two passes), and grid-stride loops over more than one thread
    from stgs_kernels import _warp

    plan_variant(scatter_groups=32, fused_feature_grad=False, wide_backward=wide)
    monkeypatch.setattr(_warp, "grid_stride_threads", lambda t, split=False: 37)
    for C, mode in ((5, "additive"), (18, "probabilistic"), (40, "probabilistic")):
        ins = random_gaussians(2, 30, C, SMALL, "cpu", scale=(0.1, 0.9), seed=C)
        out = splat_gaussians(*ins, SMALL, mode=mode, support="cube", sigma=5.0, chunk_size=7, algorithm=algorithm)
        grads = torch.autograd.grad(weighted_sum(out), ins)
        ins64 = [t.detach().double().requires_grad_() for t in ins]
        exp = ref.splat_gaussians(*ins64, SMALL, mode=mode, support="cube", sigma=5.0)
        assert_close(out, tuple(e.detach() for e in as_tuple(exp)), rtol=1e-4, atol=1e-4, what=f"{mode} C={C}")
        for name, g, e in zip(["means", "scales", "rotations", "opacities", "features"], grads,
                              torch.autograd.grad(weighted_sum(exp), ins64)):
            scale = e.abs().max().item() + 1e-12
            assert_close(g / scale, e / scale, rtol=1e-3, atol=2e-4, what=f"grad {name}")


@pytest.mark.parametrize("scale", [1e-10, 1e19, 3e19, 1e37])
def test_quaternions_of_any_norm_give_their_rotation(device, scale):
    """A quaternion's rotation does not depend on its norm: float32 quaternions scaled by up to 1e37 (whose squares
    overflow float32 from about 2e19) or down to 1e-10 give the inverse covariance of the unit quaternion, as
    float64 does (they were drawn as the identity rotation before)."""
    gen = torch.Generator().manual_seed(12)
    s = (torch.rand(64, 3, generator=gen) * 0.5 + 0.2).to(device)
    q = torch.randn(64, 4, generator=gen)
    q = (q / q.norm(dim=-1, keepdim=True)).to(device)
    m = torch.zeros_like(s)
    want = gaussian_covariance(m, s, q, 1e-4, False, False)[1]
    got = gaussian_covariance(m, s, q * scale, 1e-4, False, False)[1]
    assert_close(got, want, rtol=1e-5, atol=1e-4, what=f"quaternions x {scale}")
    want64 = ref.inverse_covariance(s.double().cpu(), q.double().cpu())
    assert_close(ref.inverse_covariance(s.cpu(), (q * scale).cpu()).double(), want64, rtol=1e-5, atol=1e-4,
                 what="reference")
