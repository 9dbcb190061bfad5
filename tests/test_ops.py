"""Every public op through the shared tester (``op_tester.py``): forward and gradients against the float64
reference on fresh random inputs, float64 gradcheck, CPU against CUDA, and one test per bad input. The family
test modules (test_splat.py, test_sampling.py, test_sparse_conv.py, test_compat_*.py) hold each op's edge
cases on top of this."""

import pytest
import torch

from stgs_kernels import (
    GridSpec,
    frame_offsets,
    gaussian_neighbours,
    project_points,
    sample_multiview,
    splat_gaussians,
    splat_gaussians_cov,
    submanifold_conv3d,
)
from stgs_kernels.compat.sparse4d import deformable_aggregation
from stgs_kernels.deform_conv import deform_conv2d
from stgs_kernels.deform_conv import reference as deform_ref
from stgs_kernels.frames import reference as frames_ref
from stgs_kernels.sampling import reference as sampling_ref
from stgs_kernels.sparse_conv import reference as conv_ref
from stgs_kernels.splat import reference as splat_ref
from stgs_kernels.testing import random_levels, random_points, surround_lidar2img

from helpers import assert_close, assert_runs_agree, random_gaussians
from op_tester import LAYOUTS, OpCase, float_outputs, gradients, halved, leaves, moved, relaid, with_leaves

GRID = GridSpec(origin=(-4.0, -3.0, -2.0), voxel_size=0.5, shape=(16, 12, 8))
TINY = GridSpec(origin=(-1.0, -1.0, -1.0), voxel_size=0.5, shape=(4, 4, 3))  # gradcheck's small size
IMG = (32, 48)
SHAPES = [(8, 12), (4, 6)]
PC = [-4.0, -4.0, -2.0, 4.0, 4.0, 2.0]


def _gen(seed):
    return torch.Generator().manual_seed(seed)


# ------------------------------------------------------------------------------------------------ splatting


def _grid(small):
    return TINY if small else GRID


def _gaussians(device, dtype, seed, small):
    K, C = (4, 2) if small else (60, 5)
    return random_gaussians(2, K, C, _grid(small), device, dtype=dtype, seed=seed, scale=(0.2, 0.6))


def _splat_case(mode, support):
    def make(device, dtype, seed, small):
        return [*_gaussians(device, dtype, seed, small), _grid(small)], {"mode": mode, "support": support}
    return OpCase(f"splat_gaussians[{mode}, {support}]", make, splat_gaussians, splat_ref.splat_gaussians, half=(4,),
                  bad={"scales width": (lambda a, k: ([a[0], a[1][..., :2], *a[2:]], k), ValueError, "scales"),
                       "sigma": (lambda a, k: (a, {**k, "sigma": -1.0}), ValueError, "sigma"),
                       "integer features": (lambda a, k: ([*a[:4], a[4].detach().int(), a[5]], k), TypeError,
                                            "features")})


def _make_cov(device, dtype, seed, small):
    m, s, r, a, f = [t.detach() for t in _gaussians(device, dtype, seed, small)]
    inv = splat_ref.inverse_covariance(s.double(), r.double()).to(dtype)
    return [m.requires_grad_(), inv.requires_grad_(), a.requires_grad_(), f.requires_grad_(), _grid(small)], {}


SPLAT_COV = OpCase("splat_gaussians_cov", _make_cov, splat_gaussians_cov, splat_ref.splat_gaussians_cov, half=(3,),
                   bad={"inv_cov width": (lambda a, k: ([a[0], a[1][..., :5], *a[2:]], k), ValueError, "inv_cov"),
                        "grid": (lambda a, k: ([*a[:4], (16, 12, 8)], k), TypeError, "grid")})


def _compat_case(prob):
    """GaussianFormer's ``LocalAggregator`` / GaussianFormer-2's probabilistic one (``compat.gaussianformer``): the
    splat of the inverse covariance's upper triangle with the cube support, read at voxel centres. The reference
    mirrors the upper triangle and splats by ``splat_ref.splat_gaussians_cov``, then reads the voxels in torch."""
    from stgs_kernels.compat.gaussianformer import LocalAggregator, ProbLocalAggregator

    def make(device, dtype, seed, small):
        m, s, r, a, f = [t.detach() for t in _gaussians(device, dtype, seed, small)]
        cov = splat_ref.full_matrix(splat_ref.inverse_covariance(s.double(), r.double())).to(dtype)
        cov = cov + torch.randn(cov.shape, generator=_gen(seed), dtype=dtype).to(device).tril(-1)  # never read
        grid = _grid(small)
        centres = grid.centers(device=device).to(dtype).reshape(-1, 3)
        pts = centres[torch.randperm(centres.shape[0], generator=_gen(seed))[:40].to(device)]
        return [pts.expand(2, -1, -1).contiguous(), m.requires_grad_(), a.requires_grad_(), f.requires_grad_(), s,
                cov.requires_grad_(), grid], {}

    def op(pts, means, opacities, features, scales, cov, grid):
        cls = ProbLocalAggregator if prob else LocalAggregator
        return cls(3.0, *grid.shape, list(grid.origin), grid.voxel_size)(pts, means, opacities, features, scales, cov)

    def reference(pts, means, opacities, features, scales, cov, grid):
        upper = cov.triu()
        sym = upper + upper.triu(1).transpose(-1, -2)
        C = features.shape[-1]
        fallback = torch.full((C,), 1.0 / (C - 1), dtype=features.dtype)
        fallback[-1] = 0.0
        out = splat_ref.splat_gaussians_cov(means, sym, opacities, features, grid, "probabilistic" if prob else
                                            "additive", "cube", 3.0, max_scales=scales.amax(-1), extras=prob,
                                            fallback_semantics=fallback if prob else None)
        cell = ((pts - torch.tensor(grid.origin, dtype=pts.dtype)) / grid.voxel_size).floor().long()
        X, Y, Z = grid.shape
        index = (cell[..., 0] * Y + cell[..., 1]) * Z + cell[..., 2]

        def at(t):  # [B, (C,) X, Y, Z] at the points -> [B, N(, C)]
            if t.dim() == 4:
                return t.flatten(1).gather(1, index)
            return t.flatten(2).gather(2, index[:, None].expand(-1, t.shape[1], -1)).transpose(1, 2)

        if not prob:
            return at(out)
        occupancy, semantics, density, _ = out
        return at(semantics), at(occupancy), at(density)

    name = "compat.ProbLocalAggregator" if prob else "compat.LocalAggregator"
    return OpCase(name, make, op, reference, half=(3,),
                  bad={"pts need grad": (lambda a, k: ([a[0].detach().requires_grad_(), *a[1:]], k), ValueError,
                                         "pts"),
                       "cov3D shape": (lambda a, k: ([*a[:5], a[5][..., :2], a[6]], k), ValueError, "cov3D")})


# ------------------------------------------------------------------------------------------------ sampling


def _views(device, dtype, seed, small):
    Q, P, N, C, G = (3, 2, 2, 4, 2) if small else (40, 3, 3, 8, 2)
    gen = _gen(seed)
    cams = surround_lidar2img(1, N, IMG, jitter=0.3, generator=gen)
    pts = random_points(1, Q, P, extent=15.0, generator=gen)
    levels = random_levels(1, N, C, SHAPES, generator=gen)
    w = torch.rand(1, Q, P, N, len(SHAPES), G, generator=gen, dtype=torch.float64)
    mv = dict(device=device, dtype=dtype)
    return ([t.to(**mv).requires_grad_() for t in levels], pts.to(**mv).requires_grad_(), cams.to(**mv),
            w.to(**mv).requires_grad_())


def _make_multiview(device, dtype, seed, small):
    levels, pts, cams, w = _views(device, dtype, seed, small)
    return [levels, pts, cams, IMG, w], {}


SAMPLE_MULTIVIEW = OpCase(
    "sample_multiview", _make_multiview, sample_multiview, sampling_ref.sample_multiview, half=(0,),
    bad={"points rank": (lambda a, k: ([a[0], a[1][0], *a[2:]], k), ValueError, "points"),
         "image_size": (lambda a, k: ([*a[:3], (0, 48), a[4]], k), ValueError, "image_size"),
         "feature_grad": (lambda a, k: (a, {"feature_grad": "sum"}), ValueError, "feature_grad")})


def _make_projection(device, dtype, seed, small):
    _, pts, cams, _ = _views(device, dtype, seed, small)
    return [pts, cams, IMG], {}


PROJECT_POINTS = OpCase(
    "project_points", _make_projection, project_points, sampling_ref.project_points,
    bad={"lidar2img rank": (lambda a, k: ([a[0], a[1][0], a[2]], k), ValueError, "lidar2img"),
         "depth_eps": (lambda a, k: (a, {"depth_eps": -1.0}), ValueError, "depth_eps")})


def _make_locations(device, dtype, seed, small):
    P, N, C, G = (4, 2, 4, 2) if small else (50, 3, 8, 2)
    gen = _gen(seed)
    S = sum(h * w for h, w in SHAPES)
    feat = torch.randn(1, N, S, C, generator=gen, dtype=torch.float64)
    locs = torch.rand(1, P, N, 2, generator=gen, dtype=torch.float64) * 1.2 - 0.1  # some outside (0, 1)
    w = torch.rand(1, P, N, len(SHAPES), G, generator=gen, dtype=torch.float64)
    shapes = torch.tensor(SHAPES)
    sizes = shapes[:, 0] * shapes[:, 1]
    mv = dict(device=device, dtype=dtype)
    return [feat.to(**mv).requires_grad_(), shapes, sizes.cumsum(0) - sizes, locs.to(**mv).requires_grad_(),
            w.to(**mv).requires_grad_()], {}


SAMPLE_LOCATIONS = OpCase(
    "deformable_aggregation", _make_locations, deformable_aggregation, sampling_ref.deformable_aggregation, half=(0,),
    bad={"v3 layout": (lambda a, k: ([a[0].flatten(1, 2), *a[1:]], k), ValueError, "layout"),
         "locations width": (lambda a, k: ([*a[:3], a[3][..., :1], a[4]], k), ValueError, "sampling_location")})


# ------------------------------------------------------------------------------------------------ convolution


def _make_conv(device, dtype, seed, small):
    K, C_in, C_out = (8, 2, 3) if small else (120, 5, 4)
    gen = _gen(seed)
    lo, hi = torch.tensor(PC[:3]), torch.tensor(PC[3:])
    m = torch.rand(1, K, 3, generator=gen, dtype=torch.float64) * (hi - lo) + lo
    f = torch.randn(1, K, C_in, generator=gen, dtype=torch.float64)
    w = torch.randn(27, C_in, C_out, generator=gen, dtype=torch.float64) / 27 ** 0.5
    mv = dict(device=device, dtype=dtype)
    return [f.to(**mv).requires_grad_(), m.to(**mv), w.to(**mv).requires_grad_()], {}


def _conv(features, means, weight):
    return submanifold_conv3d(features, gaussian_neighbours(means, 0.5, PC, 3), weight)


SUBM_CONV = OpCase(
    "submanifold_conv3d", _make_conv, _conv, lambda f, m, w: conv_ref.submanifold_conv3d(f, m, w, 0.5, PC),
    half=(0, 2), bad={"weight shape": (lambda a, k: ([a[0], a[1], a[2][:8]], k), ValueError, "weight"),
         "integer features": (lambda a, k: ([a[0].detach().long(), a[1], a[2]], k), TypeError, "features")})


def _make_deform(device, dtype, seed, small):
    B, C, H, W, C_out, G = (1, 2, 4, 5, 2, 1) if small else (2, 6, 9, 11, 4, 2)
    gen = _gen(seed)
    x = torch.randn(B, C, H, W, generator=gen, dtype=torch.float64)
    # stride 2, padding 1 on 3 x 3 taps: H_out = (H - 1) // 2 + 1; offsets of a few pixels, some taps outside
    Ho, Wo = (H - 1) // 2 + 1, (W - 1) // 2 + 1
    offset = torch.randn(B, 2 * G * 9, Ho, Wo, generator=gen, dtype=torch.float64) * 2.0
    mask = torch.rand(B, G * 9, Ho, Wo, generator=gen, dtype=torch.float64)
    weight = torch.randn(C_out, C // 2, 3, 3, generator=gen, dtype=torch.float64) / 3
    bias = torch.randn(C_out, generator=gen, dtype=torch.float64)
    mv = dict(device=device, dtype=dtype)
    return ([t.to(**mv).requires_grad_() for t in (x, offset, weight, bias)],
            {"stride": 2, "padding": 1, "mask": mask.to(**mv).requires_grad_()})


def _deform(x, offset, weight, bias, stride, padding, mask):
    return deform_conv2d(x, offset, weight, bias, stride, padding, mask=mask)


def _deform_reference(x, offset, weight, bias, stride, padding, mask):
    return deform_ref.deform_conv2d_reference(x, offset, weight, bias, stride, padding, mask=mask)


def _deform_case():
    def make(device, dtype, seed, small):
        (x, offset, weight, bias), kw = _make_deform(device, dtype, seed, small)
        return [x, offset, weight, bias, kw["stride"], kw["padding"], kw["mask"]], {}
    return OpCase(
        "deform_conv2d", make, _deform, _deform_reference, nondet_tol=1e-12, half=(0, 2, 3), half_intermediate=4.0,
        bad={"offset channels": (lambda a, k: ([a[0], a[1][:, :5], *a[2:]], k), ValueError, "offset"),
             "weight dtype": (lambda a, k: ([a[0], a[1], a[2].detach().double(), *a[3:]], k), TypeError, "weight"),
             "stride": (lambda a, k: ([*a[:4], 0, *a[5:]], k), ValueError, "stride")})


def _make_frames(device, dtype, seed, small):
    B, K, M = (1, 3, 2) if small else (2, 40, 9)
    gen = _gen(seed)
    local = torch.randn(B, K, M, 3, generator=gen, dtype=torch.float64)
    scales = torch.rand(B, K, 3, generator=gen, dtype=torch.float64) + 0.1
    rotations = torch.randn(B, K, 4, generator=gen, dtype=torch.float64)
    mv = dict(device=device, dtype=dtype)
    return [t.to(**mv).requires_grad_() for t in (local, scales, rotations)], {}


FRAME_OFFSETS = OpCase(
    "frame_offsets", _make_frames, frame_offsets, frames_ref.frame_offsets, half=(0, 1, 2),
    bad={"local width": (lambda a, k: ([a[0][..., :2], *a[1:]], k), ValueError, "local"),
         "scales shape": (lambda a, k: ([a[0], a[1][..., :1, :], a[2]], k), ValueError, "scales"),
         "integer rotations": (lambda a, k: ([a[0], a[1], a[2].detach().int()], k), TypeError, "rotations")})

CASES = [_splat_case("additive", "ellipsoid"), _splat_case("probabilistic", "cube"), SPLAT_COV, _compat_case(False),
         _compat_case(True), SAMPLE_MULTIVIEW, PROJECT_POINTS, SAMPLE_LOCATIONS, SUBM_CONV, _deform_case(),
         FRAME_OFFSETS]
BAD = [(case, name) for case in CASES for name in case.bad]


# ------------------------------------------------------------------------------------------------ the tests


def _reference_of(case, args, kwargs):
    ref_args = moved(args, device="cpu", dtype=torch.float64)
    return gradients(case.reference, ref_args, kwargs)


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_forward_and_gradients_match_reference(case, device):
    args, kwargs = case.make(device, torch.float32, 0, small=False)
    outs, grads = gradients(case.op, args, kwargs)
    want_outs, want_grads = _reference_of(case, args, kwargs)
    assert_close(outs, want_outs, case.rtol, case.atol, what=f"{case.name} forward")
    assert_close(tuple(grads), tuple(want_grads), case.grad_rtol, case.grad_atol, what=f"{case.name} gradients")


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_float64_matches_reference_to_1e9(case, device):
    """The float64 op against the float64 reference at 1e-9: an error of 0.1 % in any term (a wrong weight, a
    dropped tap, a sum in float32) cannot hide behind float32's tolerances."""
    args, kwargs = case.make(device, torch.float64, 2, small=False)
    outs, grads = gradients(case.op, args, kwargs)
    want_outs, want_grads = _reference_of(case, args, kwargs)
    assert_close(outs, want_outs, 1e-9, 1e-9, what=f"{case.name} float64 forward")
    assert_close(tuple(grads), tuple(want_grads), 1e-9, 1e-9, what=f"{case.name} float64 gradients")


# float16 / bfloat16 and their unit roundoff (half the distance between neighbouring values, relative)
HALVES = [pytest.param(torch.float16, 2.0 ** -11, id="float16"), pytest.param(torch.bfloat16, 2.0 ** -8, id="bfloat16")]


@pytest.mark.parametrize("half, u", HALVES)
@pytest.mark.parametrize("case", [c for c in CASES if c.half], ids=repr)
def test_half_inputs_give_outputs_in_their_dtype_rounded_once(case, half, u, device):
    """Half payloads (the tensors an op sums) give outputs in that dtype, each within one rounding (u relative) of
    the float64 reference on the same half values, plus float32's own tolerance: sums in half would miss it. Every
    gradient comes back in its input's dtype, as close as float32's tolerance and two roundings allow."""
    args, kwargs = case.make(device, torch.float32, 4, small=False)
    args = halved(args, case.half, half)
    outs, grads = gradients(case.op, args, kwargs)
    want_outs, want_grads = _reference_of(case, args, kwargs)
    for i, (o, w) in enumerate(zip(outs, want_outs)):
        assert o.dtype == half, f"{case.name} output {i} is {o.dtype}, not {half}"
        scale = float(w.detach().abs().max()) or 1.0
        assert_close(o, w, u + case.rtol, (case.atol + case.half_intermediate * u) * scale,
                     what=f"{case.name} {half} output {i}")
    for leaf, g, w in zip(leaves(args), grads, want_grads):
        assert g.dtype == leaf.dtype, f"{case.name}: a gradient is {g.dtype} for an input of {leaf.dtype}"
        scale = float(w.detach().abs().max()) or 1.0
        assert_close(g, w, 2 * u + case.grad_rtol, (case.grad_atol + (2 + case.half_intermediate) * u) * scale,
                     what=f"{case.name} {half} gradients")


def _long_sums(family, device, dtype):
    """Inputs whose outputs are sums of thousands of terms of about 1, and the function of them: where a half
    accumulator would lose every term below its growing sum's spacing."""
    gen = _gen(7)
    if family == "splat":  # 2,048 broad Gaussians over one spot: each voxel there sums ~2,000 of them
        K, C = 2048, 3
        m = torch.randn(1, K, 3, generator=gen) * 0.05
        s = torch.full((1, K, 3), 2.0)
        r = torch.tensor([1.0, 0.0, 0.0, 0.0]).expand(1, K, 4)
        a = torch.ones(1, K)
        f = 1.0 + 0.1 * torch.rand(1, K, C, generator=gen)
        grid = GridSpec(origin=(-1.0, -1.0, -1.0), voxel_size=0.5, shape=(4, 4, 4))
        args = [m, s, r, a, f]
        return args, 4, lambda *t: splat_gaussians(*t, grid)
    if family == "sampling":  # 512 points per query, each seen by a camera or two, at 2 levels
        Q, P, N, C = 4, 512, 3, 4
        cams = surround_lidar2img(1, N, IMG, generator=gen)
        pts = random_points(1, Q, P, extent=15.0, generator=gen)
        levels = [1.0 + 0.1 * lv for lv in random_levels(1, N, C, SHAPES, generator=gen)]
        w = torch.ones(1, Q, P, N, len(SHAPES), 1)
        return [levels, pts, cams, IMG, w], 0, sample_multiview
    # convolution: 27 offsets x 512 input channels per output
    K, C_in, C_out = 64, 512, 2
    m = torch.rand(1, K, 3, generator=gen) * 2.0 - 1.0
    f = 1.0 + 0.1 * torch.rand(1, K, C_in, generator=gen)
    w = torch.full((27, C_in, C_out), 1.0 / 64)
    return [f, m, w], 0, _conv


@pytest.mark.parametrize("half, u", HALVES)
@pytest.mark.parametrize("family", ["splat", "sampling", "conv", "conv_tiles"])
def test_long_sums_of_half_inputs_stay_within_one_rounding(family, half, u, device, conv_plan_variant):
    if family == "conv_tiles":  # the half products of the tile GEMMs (ConvPlan.half_products), on either device
        conv_plan_variant(algorithm=2, half_products=True)
        family = "conv"
    args, payload, fn = _long_sums(family, device, half)
    args = [t.to(device) if isinstance(t, torch.Tensor) else t for t in args]
    def to(t, dtype):
        if isinstance(t, list):
            return [to(x, dtype) for x in t]
        return t.to(dtype) if isinstance(t, torch.Tensor) and t.is_floating_point() else t

    args = [to(t, torch.float32) for t in args]  # geometry in float32, as a user's
    args = [[x.to(device) for x in t] if isinstance(t, list) else t for t in args]
    given = [to(t, half) if i == payload else t for i, t in enumerate(args)]
    exact = [to(t, torch.float64) for t in given]  # the same half values, in float64
    got, want = fn(*given), fn(*exact)
    assert got.dtype == half
    assert float(want.abs().max()) > 100, "the sums are meant to be long"
    err = (got.double() - want).abs()
    assert bool((err <= u * want.abs() + 1e-5 * want.abs().max()).all()), float(err.max())


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("case", CASES, ids=repr)
def test_any_memory_layout_matches_reference(case, layout, device):
    """Inputs as users may hand them (views with strided last dimensions, pointers not 16-byte aligned, padded
    rows) give the reference's outputs and gradients, whichever read path (scalar or 4-vector) the op takes."""
    args, kwargs = case.make(device, torch.float32, 6, small=False)
    moved_args = relaid(args, layout)
    for a, b in zip(leaves(args), leaves(moved_args)):
        assert torch.equal(a, b), "the relaid inputs hold other values"
    if layout == "strided":
        assert any(t.stride(-1) != 1 for t in leaves(moved_args)), "no input strided"
    outs, grads = gradients(case.op, moved_args, kwargs)
    want_outs, want_grads = _reference_of(case, args, kwargs)
    assert_close(outs, want_outs, case.rtol, case.atol, what=f"{case.name} forward ({layout})")
    assert_close(tuple(grads), tuple(want_grads), case.grad_rtol, case.grad_atol,
                 what=f"{case.name} gradients ({layout})")


@pytest.mark.parametrize("case", [c for c in CASES if c.gradcheck], ids=repr)
def test_gradcheck_float64(case, device):
    args, kwargs = case.make(device, torch.float64, 1, small=True)

    def fn(*values):
        return float_outputs(case.op(*with_leaves(args, values), **kwargs))

    # fast_mode: the Jacobian checked along random directions, not column by column
    assert torch.autograd.gradcheck(fn, tuple(leaves(args)), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True,
                                    nondet_tol=case.nondet_tol if device.type == "cuda" else 0.0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("case", CASES, ids=repr)
def test_cpu_and_cuda_agree(case):
    args, kwargs = case.make("cpu", torch.float32, 2, small=False)
    outs, grads = gradients(case.op, args, kwargs)
    gpu_outs, gpu_grads = gradients(case.op, moved(args, device="cuda"), kwargs)
    assert_close(gpu_outs, outs, 1e-5, 1e-5, what=f"{case.name} forward")
    assert_runs_agree(tuple(gpu_grads), tuple(grads), "cuda", 1e-4, 1e-5, what=f"{case.name} gradients")


@pytest.mark.parametrize("case,bad", BAD, ids=[f"{c.name}-{b}" for c, b in BAD])
def test_bad_input_is_named(case, bad, device):
    edit, error, word = case.bad[bad]
    args, kwargs = edit(*case.make(device, torch.float32, 3, small=True))
    with pytest.raises(error, match=word):
        case.op(*args, **kwargs)


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_forward_mode_ad_and_vmap_raise_naming_the_op(case, device):
    """Dual tensors, ``torch.func.jvp`` and ``torch.func.vmap`` raise an error naming the registered op, never
    zero or missing tangents."""
    import torch.autograd.forward_ad as fwAD

    args, kwargs = case.make(device, torch.float32, 7, small=True)
    values = [t.detach() for t in leaves(args)]
    with fwAD.dual_level(), pytest.raises(NotImplementedError, match="stgs::.*forward-mode"):
        case.op(*with_leaves(args, [fwAD.make_dual(v, torch.ones_like(v)) for v in values]), **kwargs)

    def fn(*xs):
        return float_outputs(case.op(*with_leaves(args, xs), **kwargs))

    # a rulebook built inside the transform (the conv case's) is refused as such: build it outside
    with pytest.raises((NotImplementedError, TypeError), match="stgs::.*forward-mode|outside the transform"):
        torch.func.jvp(fn, tuple(values), tuple(torch.ones_like(v) for v in values))
    with pytest.raises((NotImplementedError, TypeError), match="stgs::.*vmap|outside the transform"):
        torch.func.vmap(fn)(*(torch.stack([v, v]) for v in values))


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_func_vjp_matches_backward(case, device):
    """``torch.func.vjp`` (functorch's reverse mode) gives what ``torch.autograd.grad`` gives."""
    from helpers import weighted_sum

    args, kwargs = case.make(device, torch.float32, 8, small=True)
    outs, grads = gradients(case.op, args, kwargs)
    values = [t.detach() for t in leaves(args)]

    def fn(*xs):
        return weighted_sum(float_outputs(case.op(*with_leaves(args, xs), **kwargs)), 0)

    if case is SUBM_CONV:  # its rulebook is built inside the call, which a transform refuses: built outside, it works
        with pytest.raises(TypeError, match="outside the transform"):
            torch.func.vjp(fn, *values)
        nb = gaussian_neighbours(args[1], 0.5, PC, 3)

        def fn(f, w):
            return weighted_sum(float_outputs(submanifold_conv3d(f, nb, w)), 0)
    total, vjp = torch.func.vjp(fn, *values)
    got = vjp(torch.ones_like(total))
    assert_close(total, weighted_sum(outs, 0), 1e-6, 1e-6, what=f"{case.name} output")
    assert_close(tuple(got), tuple(grads), 1e-6, 1e-6, what=f"{case.name} gradients")


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_inference_mode_and_no_grad_give_the_eager_outputs(case, device):
    """Under ``torch.inference_mode()`` (inputs made inside it too) and ``torch.no_grad()`` every op gives the
    outputs of a call with gradients, and called twice, the same again (up to the GPU's atomic order)."""
    args, kwargs = case.make(device, torch.float32, 9, small=False)
    want = float_outputs(case.op(*args, **kwargs))
    for context in (torch.no_grad, torch.inference_mode):
        with context():
            fresh = moved(args)  # under inference_mode: inference tensors
            for _ in range(2):
                got = float_outputs(case.op(*fresh, **kwargs))
                # bit for bit on the CPU; on CUDA float atomics add in another order each call
                tol = 0 if device.type == "cpu" else 1e-5
                assert_close(got, tuple(w.detach() for w in want), tol, tol, what=f"{case.name} {context.__name__}")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("case", CASES, ids=repr)
def test_cuda_recorded_and_direct_launches_agree(case, monkeypatch):
    """Every op on CUDA through replayed recorded launches against one ``wp.launch`` per call (twice each:
    the first call records, the second replays)."""
    from stgs_kernels import _warp

    args, kwargs = case.make("cuda", torch.float32, 5, small=False)
    monkeypatch.setattr(_warp, "_cuda_launch", _warp._direct_launch)
    want_outs, want_grads = gradients(case.op, args, kwargs)
    monkeypatch.setattr(_warp, "_cuda_launch", _warp._recorded_launch)
    for _ in range(2):
        outs, grads = gradients(case.op, args, kwargs)
        assert_runs_agree(tuple(outs), tuple(want_outs), "cuda", 1e-5, 1e-6, what=f"{case.name} forward")
        assert_runs_agree(tuple(grads), tuple(want_grads), "cuda", 1e-5, 1e-6, what=f"{case.name} gradients")
