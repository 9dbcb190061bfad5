"""Gaussian frame offsets ``R(q) (s * p)`` (``stgs_kernels.frame_offsets``): edge cases on top of the shared op
tests (test_ops.py): quaternions at zero, tiny, huge and with tied components, empty inputs, mixed dtypes,
inference mode, and the model's reference points computed with it."""

import pytest
import torch

from stgs_kernels import frame_offsets
from stgs_kernels.frames import reference as ref

from helpers import assert_close


def _inputs(device, dtype, K=6, M=3, seed=0):
    gen = torch.Generator().manual_seed(seed)
    local = torch.randn(1, K, M, 3, generator=gen, dtype=torch.float64)
    scales = torch.rand(1, K, 3, generator=gen, dtype=torch.float64) + 0.1
    rotations = torch.randn(1, K, 4, generator=gen, dtype=torch.float64)
    return [t.to(device=device, dtype=dtype) for t in (local, scales, rotations)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_quaternions_at_zero_tiny_huge_and_tied(device, dtype):
    # the zero quaternion and one of norm below 1e-12 count as the identity with a zero gradient; huge ones (whose
    # squares overflow float32) and ties of the largest component are normalised as the reference does
    local, scales, rotations = _inputs(device, dtype, K=6)
    special = torch.tensor([[0.0, 0.0, 0.0, 0.0], [1e-14, 0.0, 0.0, 0.0], [3e20, -1e20, 2e20, 3e20],
                            [2.0, -2.0, 2.0, 2.0], [0.0, 0.0, -5.0, 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=dtype)
    rotations = special.to(device)[None].clone()
    ins = [t.detach().requires_grad_() for t in (local, scales, rotations)]
    out = frame_offsets(*ins)
    go = torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    grads = torch.autograd.grad(out, ins, go.to(out))
    ins64 = [t.detach().double().cpu().requires_grad_() for t in ins]
    exp = ref.frame_offsets(*ins64)
    exp_grads = torch.autograd.grad(exp, ins64, go)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)
    assert torch.isfinite(out).all() and all(torch.isfinite(g).all() for g in grads)
    assert_close(out, exp, **tol, what="forward")
    assert_close(out[0, :2], local[0, :2] * scales[0, :2, None, :], **tol, what="the identity stand-in")
    for name, a, e in zip(("local", "scales", "rotations"), grads, exp_grads):
        # the huge quaternion's gradient is ~1e-20: compared relative to each row's scale
        assert_close(a, e, **tol, what=name)
    assert torch.equal(grads[2][0, :2], torch.zeros_like(grads[2][0, :2]))


def test_empty_gaussians_and_points(device):
    for K, M in ((0, 3), (4, 0)):
        ins = [t.requires_grad_() for t in _inputs(device, torch.float32, K=K, M=M)]
        out = frame_offsets(*ins)
        assert out.shape == (1, K, M, 3)
        grads = torch.autograd.grad(out.sum(), ins, allow_unused=True)
        assert [tuple(g.shape) for g in grads] == [tuple(t.shape) for t in ins]
        assert all((g == 0).all() for g in grads)


def test_dtypes_promote_as_torch_does(device):
    # the output takes the inputs' promoted dtype (half local with float32 scales: float32), gradients each input's
    local, scales, rotations = _inputs(device, torch.float32)
    for dtypes, want in (((torch.bfloat16, torch.float32, torch.float32), torch.float32),
                         ((torch.bfloat16,) * 3, torch.bfloat16), ((torch.float64, torch.float32, torch.float16),
                                                                   torch.float64)):
        ins = [t.to(d).requires_grad_() for t, d in zip((local, scales, rotations), dtypes)]
        out = frame_offsets(*ins)
        assert out.dtype == want
        grads = torch.autograd.grad(out.float().sum(), ins)
        assert [g.dtype for g in grads] == list(dtypes)
        exp = ref.frame_offsets(*[t.detach().double() for t in ins])
        assert_close(out.double(), exp, rtol=1e-2 if want == torch.bfloat16 else 1e-5, atol=1e-2, what=str(dtypes))


def test_inference_mode_no_grad_and_only_the_gradients_asked_for(device):
    local, scales, rotations = _inputs(device, torch.float32)
    want = ref.frame_offsets(local, scales, rotations)
    with torch.inference_mode():
        assert_close(frame_offsets(local, scales, rotations), want, rtol=1e-5, atol=1e-6, what="inference mode")
    with torch.no_grad():
        assert_close(frame_offsets(local, scales, rotations), want, rtol=1e-5, atol=1e-6, what="no_grad")
    q = rotations.clone().requires_grad_()
    g = torch.autograd.grad(frame_offsets(local, scales, q).sum(), q)[0]
    q64 = rotations.double().requires_grad_()
    e = torch.autograd.grad(ref.frame_offsets(local.double(), scales.double(), q64).sum(), q64)[0]
    assert_close(g, e, rtol=1e-4, atol=1e-5, what="rotations alone")


def test_forward_mode_ad_raises_naming_the_op(device):
    local, scales, rotations = _inputs(device, torch.float64)
    with pytest.raises(RuntimeError, match="frame_offsets"):
        torch.func.jvp(lambda q: frame_offsets(local, scales, q), (rotations,), (torch.ones_like(rotations),))


def test_devices_must_agree():
    if not torch.cuda.is_available():
        pytest.skip("needs a second device")
    local, scales, rotations = _inputs("cpu", torch.float32)
    with pytest.raises(ValueError, match="rotations"):
        frame_offsets(local, scales, rotations.cuda())
