"""GaussianFormer / GaussianFormer-2 LocalAggregator adapters against a reference of their documented behaviour."""

import math

import pytest
import torch

from stgs_kernels import GridSpec
from stgs_kernels.compat.gaussianformer import LocalAggregator, ProbLocalAggregator
from stgs_kernels.splat import reference as ref

from helpers import random_gaussians
from op_tester import LAYOUTS, relaid

H, W, D = 12, 10, 6
PC_MIN = [-3.0, -2.5, -1.5]
VOX = 0.5
GRID = GridSpec(origin=tuple(PC_MIN), voxel_size=VOX, shape=(H, W, D))


def _gf_reference(pts, means, opac, sem, scales, inv_cov, mult, radii_min, prob):
    """Per query point, the sum over Gaussians whose cube (GaussianFormer's rule) holds the point's voxel."""
    pc_min = torch.tensor(PC_MIN, dtype=pts.dtype)
    p_int = ((pts - pc_min) / VOX).floor()
    m_int = ((means - pc_min) / VOX).floor()
    radii = torch.ceil(scales.amax(-1) * mult / VOX).clamp_min(radii_min)
    inside = ((p_int[:, None, :] - m_int[None]).abs() <= radii[None, :, None]).all(-1)  # [N, K]
    d = pts[:, None, :] - means[None]
    g = torch.exp(-0.5 * torch.einsum("nki,kij,nkj->nk", d, inv_cov, d)) * inside
    if not prob:
        return (g * opac[None]) @ sem
    p = g * opac[None] * (2 * math.pi) ** -1.5 * torch.det(inv_cov).sqrt()[None]
    s = p.sum(1, keepdim=True)
    logits = (p @ sem) / s.clamp_min(1e-9)
    C = sem.shape[-1]
    fallback = torch.full_like(logits, 1 / (C - 1))
    fallback[:, -1] = 0
    logits = torch.where(s > 1e-9, logits, fallback)
    bin_logits = 1 - torch.prod(1 - g, dim=1)
    return logits, bin_logits, g.sum(1)


def _inputs(device, B, K, C):
    m, s, r, a, f = [t.detach() for t in random_gaussians(B, K, C, GRID, device, scale=(0.2, 0.6), margin=-0.3)]
    inv = ref.full_matrix(ref.inverse_covariance(s, r))
    centres = GRID.centers(device=device).reshape(-1, 3)
    pts = centres[torch.randperm(centres.shape[0], device=device)[:300]].expand(B, -1, -1).contiguous()
    return pts, m, a, f, s, inv


@pytest.mark.parametrize("C", [18, 4])
def test_local_aggregator_matches_gaussianformer_rule(device, C):
    pts, m, a, f, s, inv = _inputs(device, 1, 50, C)
    agg = LocalAggregator(3.0, H, W, D, PC_MIN, VOX).to(device)
    out = agg(pts, m, a[..., None], f, s, inv)
    assert out.shape == (300, C)
    want = _gf_reference(pts[0].double().cpu(), m[0].double().cpu(), a[0].double().cpu(), f[0].double().cpu(),
                         s[0].double().cpu(), inv[0].double().cpu(), 3.0, 1, prob=False)
    torch.testing.assert_close(out.double().cpu(), want, rtol=1e-4, atol=1e-5)


def test_local_aggregator_batched_and_differentiable(device):
    pts, m, a, f, s, inv = _inputs(device, 2, 30, 5)
    m.requires_grad_()
    f.requires_grad_()
    agg = LocalAggregator(3.0, H, W, D, PC_MIN, VOX).to(device)
    out = agg(pts, m, a, f, s, inv)
    assert out.shape == (2, 300, 5)
    for b in range(2):
        single = agg(pts[b:b + 1], m[b:b + 1], a[b:b + 1], f[b:b + 1], s[b:b + 1], inv[b:b + 1])
        torch.testing.assert_close(out[b], single, rtol=1e-6, atol=1e-6)
    out.sum().backward()
    assert m.grad.abs().sum() > 0 and f.grad.abs().sum() > 0


@pytest.mark.parametrize("radii_min", [1, 2])
def test_prob_local_aggregator_matches_gaussianformer2_rule(device, radii_min):
    pts, m, a, f, s, inv = _inputs(device, 1, 40, 6)
    agg = ProbLocalAggregator(3.0, H, W, D, PC_MIN, VOX, radii_min=radii_min).to(device)
    logits, bins, density = agg(pts, m, a, f, s, inv)
    want = _gf_reference(pts[0].double().cpu(), m[0].double().cpu(), a[0].double().cpu(), f[0].double().cpu(),
                         s[0].double().cpu(), inv[0].double().cpu(), 3.0, radii_min, prob=True)
    for got, w in zip((logits, bins, density), want):
        torch.testing.assert_close(got.double().cpu(), w, rtol=1e-4, atol=1e-5)


def test_compat_points_off_the_grid(device):
    """On the CPU points outside the grid or off the voxel centres are refused; on CUDA (no read-back) a point
    outside reads 0 and one off the centres reads the voxel holding it."""
    pts, m, a, f, s, inv = _inputs(device, 1, 5, 3)
    agg = LocalAggregator(3.0, H, W, D, PC_MIN, VOX).to(device)
    if device.type == "cpu":
        with pytest.raises(ValueError, match="outside"):
            agg(pts + 100.0, m, a, f, s, inv)
        with pytest.raises(ValueError, match="voxel centres"):
            agg(pts + 0.1, m, a, f, s, inv)
    else:
        want = agg(pts, m, a, f, s, inv)
        moved = pts.clone()
        moved[0, :2] += 100.0
        moved[0, 2:] += 0.1 * VOX
        got = agg(moved, m, a, f, s, inv)
        assert (got[:2] == 0).all()
        torch.testing.assert_close(got[2:], want[2:], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="batch"):
        agg(pts.expand(2, -1, -1), m, a, f, s, inv)


@pytest.mark.parametrize("prob", [False, True])
def test_compat_reads_the_upper_triangle_of_cov3D_as_gaussianformer(device, prob):
    """GaussianFormer reads cov3D's entries [0, 4, 8, 1, 5, 2]: a non-symmetric cov3D acts as its upper
    triangle mirrored, and each off-diagonal gradient lands whole in the upper triangle (zeros below)."""
    pts, m, a, f, s, inv = _inputs(device, 1, 30, 5)
    noise = torch.randn(inv.shape, generator=torch.Generator().manual_seed(3)).to(device).tril(-1) * 5.0
    lopsided = (inv + noise).requires_grad_()  # the lower triangle is garbage
    agg = (ProbLocalAggregator if prob else LocalAggregator)(3.0, H, W, D, PC_MIN, VOX).to(device)
    out = agg(pts, m, a, f, s, lopsided)
    out = out[0] if prob else out
    upper = lopsided.detach().clone().requires_grad_()
    mirrored = upper.triu() + upper.triu(1).transpose(-1, -2)
    want = agg(pts, m, a, f, s, mirrored)
    want = want[0] if prob else want
    torch.testing.assert_close(out, want, rtol=1e-6, atol=1e-6)
    g = torch.randn(out.shape, generator=torch.Generator().manual_seed(4)).to(device)
    (grad,) = torch.autograd.grad(out, lopsided, g)
    (grad_want,) = torch.autograd.grad(want, upper, g)
    assert grad.tril(-1).abs().max() == 0
    assert grad.triu(1).abs().max() > 0
    torch.testing.assert_close(grad, grad_want, rtol=1e-5, atol=1e-6)


def test_query_points_are_read_anew_on_every_call(device):
    """Nothing about the query points is kept between calls: points written in place, through ``.data`` or
    inside ``inference_mode`` give the outputs at their new voxels on the next call."""
    pts, m, a, f, s, inv = _inputs(device, 1, 20, 4)
    agg = LocalAggregator(3.0, H, W, D, PC_MIN, VOX).to(device)
    first = agg(pts, m, a, f, s, inv)
    # on CUDA float atomics add in another order each call: equal up to rounding (a wrong index is off by O(1))
    tol = dict(rtol=0, atol=0) if device.type == "cpu" else dict(rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(agg(pts, m, a, f, s, inv), first, **tol)
    kept = pts.clone()
    pts.data[0, :10] = kept[0, 10:20]  # the first ten points now query the next ten's voxels
    torch.testing.assert_close(agg(pts, m, a, f, s, inv)[:10], first[10:20], **tol)
    pts.data.copy_(kept)
    with torch.inference_mode():
        frozen = pts.clone()
        torch.testing.assert_close(agg(frozen, m, a, f, s, inv), first, **tol)
        frozen[0, :10] = kept[0, 10:20]
        torch.testing.assert_close(agg(frozen, m, a, f, s, inv)[:10], first[10:20], **tol)
    if device.type == "cpu":
        pts[0, :3] += 0.1 * VOX  # in place: no longer voxel centres
        with pytest.raises(ValueError, match="voxel centres"):
            agg(pts, m, a, f, s, inv)
        pts[0, :3] -= 0.1 * VOX
    shuffled = pts[:, torch.randperm(pts.shape[1], device=device)]
    want = agg(pts, m, a, f, s, inv)
    got = agg(shuffled, m, a, f, s, inv)
    order = torch.cdist(shuffled[0], pts[0]).argmin(1)
    torch.testing.assert_close(got, want[order], **tol)


def test_a_new_points_tensor_in_freed_memory_is_checked():
    """A new tensor in the memory of a freed one (same address, shape, strides and version 0, other values) is
    checked and indexed as itself: here two tensors over one numpy buffer, the second made after the first is
    gone and the buffer rewritten."""
    pts, m, a, f, s, inv = _inputs(torch.device("cpu"), 1, 20, 4)
    agg = LocalAggregator(3.0, H, W, D, PC_MIN, VOX)
    buf = pts.numpy().copy()
    first = torch.from_numpy(buf)
    agg(first, m, a, f, s, inv)
    address = first.data_ptr()
    del first
    buf[0, 0, 0] += 0.1 * VOX  # no torch write: no version counter sees it
    off = torch.from_numpy(buf)
    assert off.data_ptr() == address
    with pytest.raises(ValueError, match="voxel centres"):
        agg(off, m, a, f, s, inv)


@pytest.mark.parametrize("prob", [False, True])
def test_all_centres_in_any_order_give_the_grid(device, prob):
    """Every voxel centre in the grid's order (GaussianFormer's head) gives the same values and gradients as the
    same points queried in another order, for B = 2."""
    pts, m, a, f, s, inv = _inputs(device, 2, 30, 5)
    centres = GRID.centers(device=device).reshape(1, -1, 3).expand(2, -1, -1).contiguous()
    order = torch.randperm(centres.shape[1], device=device)
    agg = (ProbLocalAggregator if prob else LocalAggregator)(3.0, H, W, D, PC_MIN, VOX).to(device)
    f = f.clone().requires_grad_()
    got = agg(centres, m, a, f, s, inv)
    want = agg(centres[:, order], m, a, f, s, inv)
    got, want = (got, want) if prob else ((got,), (want,))
    g = [torch.randn(w.shape, generator=torch.Generator().manual_seed(i)).to(device) for i, w in enumerate(want)]
    # on CUDA float atomics add in another order each call: equal up to rounding (a wrong index is off by O(1))
    tol = dict(rtol=0, atol=0) if device.type == "cpu" else dict(rtol=1e-5, atol=1e-6)
    for x, w in zip(got, want):
        assert x.shape == w.shape
        torch.testing.assert_close(x[:, order], w, **tol)
    (grad,) = torch.autograd.grad(got, f, [gi[:, order.argsort()] for gi in g])
    (grad_want,) = torch.autograd.grad(want, f, g)
    torch.testing.assert_close(grad, grad_want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("prob", [False, True])
def test_adapters_take_inputs_in_any_memory_layout(device, prob, layout):
    """GaussianFormer slices its Gaussians' fields out of one anchor tensor (views with padded rows and
    offsets, see ``op_tester.relaid``): in any layout the adapters give the documented rule's outputs, and the
    gradients of a contiguous call."""
    pts, m, a, f, s, inv = _inputs(device, 1, 40, 6)
    leaves = [t.requires_grad_() for t in (m, a, f, inv)]
    agg = (ProbLocalAggregator if prob else LocalAggregator)(3.0, H, W, D, PC_MIN, VOX).to(device)
    args = [pts, m, a, f, s, inv]
    moved = relaid(args, layout)
    for x, y in zip(args, moved):
        assert torch.equal(x, y) and y.requires_grad == x.requires_grad
    got, want = agg(*moved), agg(*args)
    got, want = (got, want) if prob else ((got,), (want,))
    rule = _gf_reference(*(t.detach().double().cpu()[0] for t in (pts, m, a, f, s, inv)), 3.0, 1, prob=prob)
    rule = rule if prob else (rule,)
    for x, r in zip(got, rule):
        torch.testing.assert_close(x.double().cpu(), r, rtol=1e-4, atol=1e-5)
    g = [torch.randn(w.shape, generator=torch.Generator().manual_seed(i)).to(device) for i, w in enumerate(want)]
    grads = torch.autograd.grad(got, [t for t in moved if t.requires_grad], g)
    grads_want = torch.autograd.grad(want, leaves, g)
    for x, w in zip(grads, grads_want):
        # two float32 calls whose CUDA atomics add in different orders: each gradient is a sum of terms of both
        # signs, so the rounding error scales with the largest gradient, not with each element (a layout bug is
        # off by O(1))
        torch.testing.assert_close(x, w, rtol=1e-5, atol=1e-5 * w.abs().max().item())


@pytest.mark.parametrize("mode", ["additive", "probabilistic"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_splat_read_at_query_points_against_torch(monkeypatch, device, dtype, mode):
    """``splat_cov_rows(..., query=pts)`` (the splat read at the points in its op, ``stgs::splat_grid_query``) against
    the grid rows of the same splat gathered by torch: points anywhere (outside the grid, NaN, off the centres,
    several in one voxel), B = 2, every output element written (poisoned), the gradients of means, inverse
    covariances, opacities and features against those through torch's gather; float64 gradcheck."""
    from stgs_kernels.splat import custom_ops as ops
    from stgs_kernels.splat.op import splat_cov_rows

    # every uninitialised output of the ops filled with NaN (floats) or -7 (indices)
    monkeypatch.setattr(ops, "_empty", lambda like, *shape: like.new_full(shape, float("nan")))
    monkeypatch.setattr(ops, "_empty_index", lambda like, dtype, *shape: torch.full(shape, -7, dtype=dtype,
                                                                                    device=like.device))
    gen = torch.Generator().manual_seed(8)
    B, C, N, K = 2, 5, 70, 30
    m, s, r, a, f = [t.detach().to(dtype) for t in random_gaussians(B, K, C, GRID, device, scale=(0.2, 0.6))]
    inv = ref.inverse_covariance(s, r)
    lo, hi = torch.tensor(GRID.origin), torch.tensor(GRID.origin) + torch.tensor(GRID.shape) * GRID.voxel_size
    pts = (torch.rand(B, N, 3, generator=gen, dtype=dtype) * (hi - lo + 2) + lo - 1).to(device)
    pts[0, 0] = float("nan")
    pts[1, 1:4] = pts[1, 4]  # one voxel, four points
    X, Y, Z = GRID.shape
    cell = ((pts - lo.to(pts)) / GRID.voxel_size).floor()
    inside = ((cell >= 0) & (cell < torch.tensor(GRID.shape).to(pts))).all(-1)
    assert 0 < int(inside.sum()) < B * N
    linear = torch.where(inside[..., None], cell, 0.0).long()
    linear = (linear[..., 0] * Y + linear[..., 1]) * Z + linear[..., 2]

    def at_points(rows):
        if rows.dim() == 2:
            return rows.gather(1, linear) * inside
        return rows.gather(1, linear[..., None].expand(-1, -1, rows.shape[-1])) * inside[..., None]

    inputs = [t.clone().requires_grad_() for t in (m, inv, a, f)]
    options = dict(mode=mode, support="cube", sigma=3.0, max_scales=s)
    got = splat_cov_rows(*inputs[:4], GRID, **options, query=pts)
    rows = splat_cov_rows(*inputs[:4], GRID, **options)
    want = at_points(rows) if mode == "additive" else (at_points(rows[0]), at_points(rows[1]),
                                                        at_points(rows[2][..., C + 1]))
    got, want = (got,) if mode == "additive" else got, (want,) if mode == "additive" else want
    for x, w in zip(got, want):
        assert torch.isfinite(x).all()
        # the same sums bit for bit on the CPU; on CUDA two calls' float atomics add in different orders
        tol = 0.0 if device == "cpu" else 8 * torch.finfo(dtype).eps * w.abs().max().item()
        torch.testing.assert_close(x, w, rtol=0, atol=tol)
    weights = [torch.randn(w.shape, generator=gen, dtype=dtype).to(device) for w in want]
    grads = torch.autograd.grad(sum((x * g).sum() for x, g in zip(got, weights)), inputs)
    grads_want = torch.autograd.grad(sum((w * g).sum() for w, g in zip(want, weights)), inputs)
    for x, w in zip(grads, grads_want):
        torch.testing.assert_close(x, w, rtol=1e-5, atol=1e-5 * w.abs().max().item())
    with pytest.raises(ValueError, match="max_scales"):
        splat_cov_rows(*inputs[:4], GRID, mode=mode, support="cube", query=pts)
    with pytest.raises(ValueError, match="query must have shape"):
        splat_cov_rows(*inputs[:4], GRID, **options, query=pts[0])
    with pytest.raises(ValueError, match="upper_triangle"):
        splat_cov_rows(*inputs[:4], GRID, **options, upper_triangle=True)
    if dtype == torch.float64:
        few = [t[:1, :3].detach().clone().requires_grad_() for t in (m, inv, a, f)]
        centres = GRID.centers(device).reshape(1, -1, 3).to(dtype)
        near = centres[:, ((centres[0, :, None] - m[0, :3]).norm(dim=-1).min(-1).values < 1.0)]  # points they reach

        def fn(*args):
            return splat_cov_rows(*args, GRID, mode=mode, support="ellipsoid", sigma=3.0, query=near)

        assert torch.autograd.gradcheck(fn, tuple(few), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_query_rows_past_32_bits_raise():
    """The points' grid rows are 32-bit: batch entries x voxels of 2^31 or more raise ``ValueError`` before any
    launch, rather than wrapping around into other rows."""
    from stgs_kernels._warp import grid_arg
    from stgs_kernels.splat import custom_ops as ops

    pts = (torch.tensor(GRID.origin) + 0.5 * GRID.voxel_size).expand(4, 3).contiguous()  # the first voxel
    grid = grid_arg(GRID.origin, GRID.voxel_size, GRID.shape, torch.float32)
    cells = ops._point_rows(pts, 2 ** 29 - 1, 1, grid)  # four grids of 2^29 - 1 voxels: rows below 2^31
    assert cells.dtype == torch.int32 and cells.tolist() == [b * (2 ** 29 - 1) for b in range(4)]
    with pytest.raises(ValueError, match="32-bit rows"):
        ops._point_rows(pts, 2 ** 29, 1, grid)


@pytest.mark.parametrize("half", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("prob", [False, True])
def test_half_semantics_are_read_and_written_as_stored(monkeypatch, device, prob, half):
    """Half semantics reach the weights kernel as stored (no float32 copy), the results at the points are written
    in their dtype and their gradient read in it (no float32 round trip of either): the same values as the
    float32 semantics of the same half values with their results rounded once, the gradients too (on CUDA within
    one rounding: float atomics add in any order)."""
    from stgs_kernels.splat import custom_ops as ops

    seen = []
    for name in ("_gaussian_weights", "_query_backward"):
        real = getattr(ops, name)

        def spy(*args, _real=real, _name=name, **kw):
            seen.append((_name, args[1].dtype if _name == "_gaussian_weights" else args[0].dtype))
            return _real(*args, **kw)
        monkeypatch.setattr(ops, name, spy)
    m, s, r, a, f = random_gaussians(1, 40, 18, GRID, device, scale=(0.2, 0.7), seed=21)
    inv = ref.full_matrix(ref.inverse_covariance(s, r)).detach()
    X, Y, Z = GRID.shape
    idx = torch.stack(torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij"), -1)
    pts = (torch.tensor(PC_MIN) + (idx.reshape(1, -1, 3).float() + 0.5) * VOX).to(device)
    agg = (ProbLocalAggregator if prob else LocalAggregator)(3.0, H, W, D, PC_MIN, VOX).to(device)
    sem_h = f.detach().to(half).requires_grad_()
    sem_f = sem_h.detach().float().requires_grad_()
    outs_h = agg(pts, m.detach(), a.detach(), sem_h, s.detach(), inv)
    assert ("_gaussian_weights", half) in seen
    outs_f = agg(pts, m.detach(), a.detach(), sem_f, s.detach(), inv)
    outs_h, outs_f = (outs_h, outs_f) if prob else ((outs_h,), (outs_f,))
    gen = torch.Generator().manual_seed(2)
    weights = [torch.randn(o.shape, generator=gen).to(device) for o in outs_f]
    for oh, of in zip(outs_h, outs_f):
        assert oh.dtype == half
        ulp = 0 if device == "cpu" else 2 ** -7 * of.abs().max().item()
        torch.testing.assert_close(oh.float(), of.to(half).float(), rtol=0, atol=ulp)
    gh, = torch.autograd.grad(sum((o * w.to(half)).sum() for o, w in zip(outs_h, weights)), sem_h)
    gf, = torch.autograd.grad(sum((o * w.to(half).float()).sum() for o, w in zip(outs_f, weights)), sem_f)
    assert ("_query_backward", half) in seen
    assert gh.dtype == half
    ulp = 0 if device == "cpu" else 2 ** -7 * gf.abs().max().item()
    torch.testing.assert_close(gh.float(), gf.to(half).float(), rtol=0, atol=ulp)
