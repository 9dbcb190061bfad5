"""The deformable convolution's edge cases on top of the shared op tests (test_ops.py): equality with
torchvision's op over strides, paddings, dilations, groups and offset groups, with and without mask and bias;
float64 against the float64 reference to 1e-9; every chunking of the output pixels alike; float16 / bfloat16
against float64; taps outside the image and non-finite offsets; autocast; the module and its state dicts."""

import math

import pytest
import torch

from stgs_kernels import DeformConv2d, deform_conv2d
from stgs_kernels.deform_conv import override_deform_conv_plan
from stgs_kernels.deform_conv.reference import deform_conv2d_reference

from helpers import weighted_sum

# (stride, padding, dilation, groups, offset groups, kernel size, mask, bias)
CONFIGS = [
    ((1, 1), (1, 1), (1, 1), 1, 1, (3, 3), True, True),
    ((2, 2), (1, 1), (1, 1), 1, 1, (3, 3), True, False),
    ((1, 2), (0, 2), (2, 1), 2, 1, (3, 3), True, True),
    ((1, 1), (2, 1), (1, 1), 1, 4, (3, 2), True, False),
    ((2, 1), (1, 1), (1, 2), 2, 2, (1, 3), False, True),
    ((3, 3), (0, 0), (1, 1), 4, 2, (2, 2), False, False),
]
# the plan's layouts: channels first; channels last, the columns by single channels and the input's gradient
# gathered per pixel (the deterministic plan's), or both by runs of 4 channels, the input's gradient by each tap's
# atomics (where C / groups and C / offset_groups are multiples of 4)
LAYOUTS = {"channels_first": dict(channels_last=False),
           "channels_last": dict(channels_last=True, input_grad_atomics=False, column_runs=False),
           "channels_last_atomics": dict(channels_last=True, input_grad_atomics=True, column_runs=True)}
IDS = [f"s{c[0]}-p{c[1]}-d{c[2]}-g{c[3]}-og{c[4]}-k{c[5]}-{'mask' if c[6] else 'v1'}" for c in CONFIGS]


def _inputs(config, device, dtype=torch.float64, B=2, C=8, H=10, W=13, C_out=8, seed=0, spread=3.0):
    stride, padding, dilation, groups, G, (kh, kw), use_mask, use_bias = config
    gen = torch.Generator().manual_seed(seed)
    Ho = (H + 2 * padding[0] - dilation[0] * (kh - 1) - 1) // stride[0] + 1
    Wo = (W + 2 * padding[1] - dilation[1] * (kw - 1) - 1) // stride[1] + 1
    t = {"input": torch.randn(B, C, H, W, generator=gen, dtype=torch.float64),
         # offsets of a few pixels: taps off the image on every side, and fractions everywhere
         "offset": torch.randn(B, 2 * G * kh * kw, Ho, Wo, generator=gen, dtype=torch.float64) * spread,
         "weight": torch.randn(C_out, C // groups, kh, kw, generator=gen, dtype=torch.float64) / math.sqrt(C * kh * kw)}
    if use_mask:
        t["mask"] = torch.rand(B, G * kh * kw, Ho, Wo, generator=gen, dtype=torch.float64)
    if use_bias:
        t["bias"] = torch.randn(C_out, generator=gen, dtype=torch.float64)
    t = {k: v.to(device=device, dtype=dtype).requires_grad_() for k, v in t.items()}
    return t, dict(stride=stride, padding=padding, dilation=dilation)


def _run(fn, t, geometry, seed=1):
    out = fn(t["input"], t["offset"], t["weight"], t.get("bias"), mask=t.get("mask"), **geometry)
    names = sorted(t)
    grads = torch.autograd.grad(weighted_sum((out,), seed), [t[n] for n in names])
    return out, dict(zip(names, grads))


def _assert_all_close(got, want, rtol, atol, what):
    out, grads = got
    out_w, grads_w = want
    torch.testing.assert_close(out, out_w.to(out), rtol=rtol, atol=atol, msg=lambda m: f"{what} output: {m}")
    for name in grads_w:
        g, w = grads[name], grads_w[name]
        scale = max(1.0, w.abs().max().item())
        torch.testing.assert_close(g, w.to(g), rtol=rtol, atol=atol * scale,
                                   msg=lambda m, n=name: f"{what} grad {n}: {m}")


@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_matches_torchvision(config):
    """The same call through torchvision's op (CPU, float64 and float32): output and every gradient."""
    tv = pytest.importorskip("torchvision.ops")
    for dtype, tol in ((torch.float64, 1e-10), (torch.float32, 2e-5)):
        t, geometry = _inputs(config, "cpu", dtype)
        _assert_all_close(_run(deform_conv2d, t, geometry), _run(tv.deform_conv2d, t, geometry), tol, tol,
                          f"torchvision {dtype}")


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("config", CONFIGS, ids=IDS)
def test_float64_matches_the_reference(config, layout, device):
    """float64 against the float64 reference at 1e-9 (a 0.1 % error in any tap cannot hide), in both layouts
    (channels last: the input's gradient gathered by the input pixels)."""
    t, geometry = _inputs(config, device)
    ref = {k: v.detach().cpu().requires_grad_() for k, v in t.items()}
    want = _run(deform_conv2d_reference, ref, geometry)
    with override_deform_conv_plan(**LAYOUTS[layout]):
        got = _run(deform_conv2d, t, geometry)
    _assert_all_close(got, want, 1e-9, 1e-9, "float64")
    with override_deform_conv_plan(conv_products=False):
        _assert_all_close(_run(deform_conv2d, t, geometry), want, 1e-9, 1e-9, "float64 by matmul")


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("config", CONFIGS[:4], ids=IDS[:4])
def test_gradcheck(config, layout, device):
    t, geometry = _inputs(config, device, B=1, C=4, H=5, W=6, C_out=2, spread=1.5)
    names = sorted(t)

    def fn(*values):
        d = dict(zip(names, values))
        return deform_conv2d(d["input"], d["offset"], d["weight"], d.get("bias"), mask=d.get("mask"), **geometry)
    # on CUDA the input's gradient is added with float atomics (channels first also the offsets' and mask's), but
    # for the channels-last gather: two backward runs differ in their last bits
    tol = 1e-12 if device.type == "cuda" and layout != "channels_last" else 0.0
    with override_deform_conv_plan(**LAYOUTS[layout]):
        assert torch.autograd.gradcheck(fn, [t[n] for n in names], nondet_tol=tol)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("conv_products", [True, False])
@pytest.mark.parametrize("chunk", [4, 200, 2800, 20000, 2 ** 25])  # bytes: 1 .. 2^23 float32 elements
def test_every_chunking_gives_the_same_results(chunk, conv_products, layout, device):
    """Runs of single pixels, of part of an image (a short last run), of whole images (a short last chunk)
    and the whole batch, products by convolution or by matmul, in both layouts (channels last: each chunk
    gathering its own taps' share of the input's gradient): the same outputs and gradients, every output
    element written."""
    t, geometry = _inputs(CONFIGS[0], device, dtype=torch.float32, B=3, C=4, H=7, W=9)
    want = _run(deform_conv2d, t, geometry)
    if device.type == "cuda":
        # poisoned memory for the outputs: the caching allocator hands out what was freed
        torch.full((1 << 22,), float("nan"), device=device)
    with override_deform_conv_plan(chunk_bytes=chunk, conv_products=conv_products, **LAYOUTS[layout]):
        got = _run(deform_conv2d, t, geometry)
    assert torch.isfinite(got[0]).all()
    _assert_all_close(got, want, 1e-5, 1e-6, f"chunk {chunk}")


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("tap_channels", [0, 1, 3, 8])
def test_every_channel_slicing_matches_the_reference(tap_channels, layout, device):
    """Threads taking all of a tap's (or an input pixel's) channels, one, or slices of 3 (a short last one) or 8
    (more than a group has), and channels last (a block's lanes over the channels, whatever tap_channels says):
    float64 against the reference at 1e-9, offset and mask gradients summed over the slices."""
    t, geometry = _inputs(CONFIGS[3], device)  # 4 offset groups of 2 channels
    t2, geometry2 = _inputs(CONFIGS[0], device, C=7)  # one group of 7 channels
    for tensors, geo in ((t, geometry), (t2, geometry2)):
        ref = {k: v.detach().cpu().requires_grad_() for k, v in tensors.items()}
        with override_deform_conv_plan(tap_channels=tap_channels, **LAYOUTS[layout]):
            got = _run(deform_conv2d, tensors, geo)
        _assert_all_close(got, _run(deform_conv2d_reference, ref, geo), 1e-9, 1e-9, f"tap_channels {tap_channels}")


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("config", CONFIGS[:3], ids=IDS[:3])
def test_half_precision_against_float64(config, dtype, layout, device):
    """float16 / bfloat16 input, weight and bias in, output and their gradients out in that dtype, offsets and
    mask in float32 with float32 gradients; errors of the half storage's rounding, not of half sums (a sum
    accumulated in half over C k^2 = 72 terms would be several times off)."""
    t, geometry = _inputs(config, device, C=8, C_out=4)
    half = {k: (v.detach().to(dtype) if k in ("input", "weight", "bias") else v.detach().float()).requires_grad_()
            for k, v in t.items()}
    ref = {k: v.detach().double().cpu().requires_grad_() for k, v in half.items()}  # the same rounded values
    with override_deform_conv_plan(**LAYOUTS[layout]):
        got = _run(deform_conv2d, half, geometry)
    assert got[0].dtype == dtype
    for k, g in got[1].items():
        assert g.dtype == half[k].dtype, k
    eps = {torch.float16: 2 ** -10, torch.bfloat16: 2 ** -7}[dtype]
    _assert_all_close(got, _run(deform_conv2d_reference, ref, geometry), 8 * eps, 8 * eps, f"{dtype}")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_taps_outside_and_non_finite_offsets_read_zero(layout, device):
    """Every tap far outside the image, or at a NaN / inf offset, reads zero and gets zero gradients (channels last:
    no input pixel has an entry); taps at the image's edge agree with torchvision's convention (-1 < y < H)."""
    t, geometry = _inputs(CONFIGS[0], device, B=1, C=2, H=5, W=6, C_out=2)
    with torch.no_grad():
        t["offset"][:, 0::2] = 100.0
        t["offset"][:, 1, 0, 0] = float("nan")
        t["offset"][:, 3, 0, 1] = float("inf")
        t["offset"][:, 5, 1, 1] = -float("inf")
    with override_deform_conv_plan(**LAYOUTS[layout]):
        out, grads = _run(deform_conv2d, t, geometry)
    torch.testing.assert_close(out, t["bias"].detach().view(1, -1, 1, 1).expand_as(out))
    for name in ("input", "offset", "mask", "weight"):
        assert torch.equal(grads[name], torch.zeros_like(grads[name])), name


def test_channels_last_gradients_are_the_same_every_run(device):
    """Channels last, every gradient is summed in one order (the input's gathered per pixel, the offsets' and
    mask's by a block reduction): two backward runs agree bit for bit (channels first, on CUDA, the atomics'
    sums differ in their last bits from run to run), and agree with the channels-first ones."""
    t, geometry = _inputs(CONFIGS[0], device, dtype=torch.float32, B=2, C=48, H=24, W=31, C_out=8, spread=1.0)
    with override_deform_conv_plan(**LAYOUTS["channels_last"]):
        first = _run(deform_conv2d, t, geometry)[1]
        second = _run(deform_conv2d, t, geometry)[1]
    with override_deform_conv_plan(channels_last=False):
        other = _run(deform_conv2d, t, geometry)[1]
    for name in first:
        assert torch.equal(first[name], second[name]), name
        scale = other[name].abs().max().item()  # float32 sums over 1,488 pixels, in another order
        torch.testing.assert_close(first[name], other[name], rtol=1e-5, atol=1e-5 * scale,
                                   msg=lambda m, n=name: f"{n}: {m}")


def test_deterministic_algorithms_take_the_channels_last_layout():
    """CUDA: channels last with the input's gradient by atomics (the convolution-like plan: channels first), under
    deterministic algorithms channels last with it gathered, either way; the CPU channels first."""
    from stgs_kernels.deform_conv import plan_deform_conv

    def layouts(device):
        return [(p.channels_last, p.input_grad_atomics) for p in (plan_deform_conv(device),
                                                                   plan_deform_conv(device, as_convolution=True))]
    assert layouts("cuda") == [(True, True), (False, True)] and not plan_deform_conv("cpu").channels_last
    torch.use_deterministic_algorithms(True)
    try:
        assert layouts("cuda") == [(True, False), (True, False)]
        assert not plan_deform_conv("cpu").channels_last  # the CPU's adds run in a fixed order already
    finally:
        torch.use_deterministic_algorithms(False)
    assert layouts("cuda") == [(True, True), (False, True)]


def test_input_grad_atomics_take_runs_of_4_channels():
    """The channels-last input gradient by 4-channel atomics where every convolution group's and offset group's
    channels come in runs of 4, else gathered (sizes only, from meta tensors)."""
    from stgs_kernels.deform_conv import DeformConvPlan
    from stgs_kernels.deform_conv.custom_ops import _Shape

    plan = DeformConvPlan(chunk_bytes=2 ** 26, conv_products=False, tap_channels=8, channels_last=True,
                          input_grad_atomics=True)
    for C, groups, G, atomics in ((8, 1, 1, True), (8, 2, 1, True), (8, 1, 2, True), (8, 4, 1, False),
                                  (8, 1, 4, False), (12, 1, 1, True), (6, 1, 1, False)):
        x = torch.empty(1, C, 5, 5, device="meta")
        weight = torch.empty(4, C // groups, 3, 3, device="meta")
        offset = torch.empty(1, 18 * G, 5, 5, device="meta")
        assert _Shape(x, offset, weight, (1, 1, 1, 1, 1, 1, G), plan).tap_atomics is atomics, (C, groups, G)
    off = DeformConvPlan(chunk_bytes=2 ** 26, conv_products=False, tap_channels=8, channels_last=True)
    assert not _Shape(x.new_empty(1, 8, 5, 5), offset[:, :18], weight.new_empty(4, 8, 3, 3), (1, 1, 1, 1, 1, 1, 1),
                      off).tap_atomics


def test_calls_of_2_to_the_29_taps_take_the_channels_first_layout():
    """The channels-last path indexes the taps' four corners with int32: a call with more falls back (sizes only,
    read from meta tensors)."""
    from stgs_kernels.deform_conv import DeformConvPlan
    from stgs_kernels.deform_conv.custom_ops import _Shape

    plan = DeformConvPlan(chunk_bytes=2 ** 26, conv_products=False, tap_channels=8, channels_last=True)
    weight = torch.empty(2, 1, 3, 3, device="meta")
    geometry = (1, 1, 1, 1, 1, 1, 1)
    for side, last in ((8192, False), (4096, True)):  # 4 x 9 x side^2 corners: 2.4e9 and 6.0e8
        x = torch.empty(1, 1, side, side, device="meta")
        offset = torch.empty(1, 18, side, side, device="meta")
        assert _Shape(x, offset, weight, geometry, plan).channels_last is last, side


def test_empty_batch(device):
    t, geometry = _inputs(CONFIGS[0], device, B=0)
    out, grads = _run(deform_conv2d, t, geometry)
    assert out.shape == (0, 8, 10, 13)
    assert all(torch.equal(g, torch.zeros_like(g)) for g in grads.values())


def test_autocast_runs_in_the_autocast_dtype():
    t, geometry = _inputs(CONFIGS[0], "cpu", dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, grads = _run(deform_conv2d, t, geometry)
    assert out.dtype == torch.bfloat16
    assert all(g.dtype == torch.float32 for g in grads.values())
    want = _run(deform_conv2d, t, geometry)
    _assert_all_close((out, grads), want, 0.05, 0.05, "autocast")
    # the input already in the autocast dtype (a layer before it under autocast) beside float32 weight and bias
    half = {**t, "input": t["input"].detach().bfloat16().requires_grad_()}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out, grads = _run(deform_conv2d, half, geometry)
    assert out.dtype == torch.bfloat16 and grads["input"].dtype == torch.bfloat16
    assert all(grads[n].dtype == torch.float32 for n in grads if n != "input")
    _assert_all_close((out, grads), want, 0.05, 0.05, "autocast, half input")


@pytest.mark.parametrize("bad,error,word", [
    (lambda t: {**t, "input": t["input"][0]}, ValueError, "input"),
    (lambda t: {**t, "offset": t["offset"][..., :-1]}, ValueError, "offset"),
    (lambda t: {**t, "mask": t["mask"][:, :-1]}, ValueError, "mask"),
    (lambda t: {**t, "bias": t["bias"][:-1]}, ValueError, "bias"),
    (lambda t: {**t, "weight": t["weight"][:, :3]}, ValueError, "weight.shape[1]"),
    (lambda t: {**t, "weight": t["weight"][:5], "bias": t["bias"][:5]}, ValueError, "out_channels"),
    (lambda t: {**t, "input": t["input"].detach().int()}, TypeError, "input"),
    (lambda t: {**t, "weight": t["weight"].detach().float()}, TypeError, "weight"),
])
def test_bad_input_is_named(bad, error, word):
    t, geometry = _inputs(CONFIGS[2], "cpu")
    t = bad(t)
    with pytest.raises(error, match=word.replace("[", r"\[").replace("]", r"\]")):
        deform_conv2d(t["input"], t["offset"], t["weight"], t.get("bias"), mask=t.get("mask"), **geometry)


@pytest.mark.parametrize("geometry,word", [({"stride": 0}, "stride"), ({"padding": -1}, "padding"),
                                           ({"dilation": (1, 2, 3)}, "dilation"), ({"padding": 1.5}, "padding")])
def test_bad_geometry_is_named(geometry, word):
    t, _ = _inputs(CONFIGS[0], "cpu")
    with pytest.raises(ValueError, match=word):
        deform_conv2d(t["input"], t["offset"], t["weight"], **geometry)


def test_kernel_larger_than_the_input():
    x = torch.randn(1, 2, 2, 2)
    with pytest.raises(ValueError, match="does not fit"):
        deform_conv2d(x, torch.zeros(1, 18, 1, 1), torch.randn(2, 2, 3, 3))


def test_module_loads_torchvision_state_dicts():
    tv = pytest.importorskip("torchvision.ops")
    theirs = tv.DeformConv2d(8, 6, 3, stride=2, padding=1, dilation=1, groups=2)
    ours = DeformConv2d(8, 6, 3, stride=2, padding=1, groups=2)
    ours.load_state_dict(theirs.state_dict())
    x = torch.randn(2, 8, 9, 10)
    offset = torch.randn(2, 18, 5, 5)
    mask = torch.rand(2, 9, 5, 5)
    torch.testing.assert_close(ours(x, offset, mask), theirs(x, offset, mask), rtol=1e-5, atol=1e-5)
    assert "kernel_size=(3, 3)" in repr(ours)
    theirs.load_state_dict(DeformConv2d(8, 6, 3, groups=2).state_dict())


def test_module_rejects_bad_sizes():
    with pytest.raises(ValueError, match="groups"):
        DeformConv2d(6, 4, 3, groups=4)


@pytest.mark.parametrize("conv_products", [True, False])
def test_a_frozen_weight_still_gives_the_input_and_offset_gradients(conv_products, device):
    """The backward without the weight's gradient (a frozen layer: no columns recomputed) against the reference."""
    t, geometry = _inputs(CONFIGS[2], device)
    t["weight"].requires_grad_(False)
    ref = {k: v.detach().cpu().requires_grad_(v.requires_grad) for k, v in t.items()}
    with override_deform_conv_plan(conv_products=conv_products, chunk_bytes=2400):
        names = [n for n in sorted(t) if t[n].requires_grad]
        out = deform_conv2d(t["input"], t["offset"], t["weight"], t.get("bias"), mask=t.get("mask"), **geometry)
        grads = torch.autograd.grad(weighted_sum((out,), 1), [t[n] for n in names])
    want = deform_conv2d_reference(ref["input"], ref["offset"], ref["weight"], ref.get("bias"), mask=ref.get("mask"),
                                   **geometry)
    wants = torch.autograd.grad(weighted_sum((want,), 1), [ref[n] for n in names])
    for n, g, w in zip(names, grads, wants):
        torch.testing.assert_close(g, w.to(g), rtol=1e-9, atol=1e-9, msg=lambda m, n=n: f"{n}: {m}")


@pytest.mark.parametrize("tf32", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_as_convolution_plans_take_cudnns_precision(tf32, dtype, device, monkeypatch):
    """``plan_deform_conv(..., as_convolution=True)`` (the encoder's DCN layers): on CUDA the float32 products run
    through cuDNN's convolution where ``torch.backends.cudnn.allow_tf32`` is on (then within TF32 rounding of the
    float64 reference), else as the default plan's; float64, and the CPU (whose products are convolutions
    anyway), as ever."""
    from stgs_kernels.deform_conv import plan_deform_conv

    plan = plan_deform_conv(device.type, as_convolution=True)
    assert plan.tf32_convolution == (device.type == "cuda") and not plan_deform_conv(device.type).tf32_convolution
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", tf32)
    conv1d, calls = torch.nn.functional.conv1d, []
    monkeypatch.setattr(torch.nn.functional, "conv1d", lambda *a, **k: calls.append(1) or conv1d(*a, **k))
    t, geometry = _inputs(CONFIGS[0], device, dtype=dtype, C=16, C_out=24)
    got = _run(lambda *a, **k: deform_conv2d(*a, **k, plan=plan), t, geometry)
    convolutions = device.type == "cpu" or (tf32 and dtype == torch.float32)
    assert bool(calls) == convolutions
    ref = {k: v.detach().double().cpu().requires_grad_() for k, v in t.items()}
    tol = 1e-9 if dtype == torch.float64 else 1e-2 if convolutions and device.type == "cuda" else 1e-4
    _assert_all_close(got, _run(deform_conv2d_reference, ref, geometry), tol, tol, f"tf32={tf32}")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_channels_last_input_is_read_in_place(layout, device):
    """A channels-last input (a channels-last backbone's activations) gives the contiguous input's output and
    gradients (float64, to rounding), the output and the input's gradient laid out channels last as well."""
    t, geometry = _inputs(CONFIGS[0], device, C=8, C_out=12)
    last = {k: (v.detach().contiguous(memory_format=torch.channels_last) if k == "input" else v.detach())
            .requires_grad_() for k, v in t.items()}
    assert not last["input"].is_contiguous()
    with override_deform_conv_plan(**LAYOUTS[layout]):
        want = _run(deform_conv2d, t, geometry)
        got = _run(deform_conv2d, last, geometry)
    assert got[0].is_contiguous(memory_format=torch.channels_last) and not got[0].is_contiguous()
    assert got[1]["input"].is_contiguous(memory_format=torch.channels_last)
    _assert_all_close(got, want, 1e-12, 1e-12, "channels-last input")
