"""quaternion_to_matrix: the rotation a quaternion applies, for any scale and sign of it, and its gradient."""

import pytest
import torch

from stgs_kernels import quaternion_to_matrix


def _hamilton(a, b):
    """The quaternion product ``a b`` of ``[..., 4]`` (w, x, y, z) tensors."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _rotation_by_products(q):
    """Column j: the vector part of ``u e_j u*`` with ``u = q / |q|`` (the rotation spelled as quaternion products)."""
    u = q / q.norm(dim=-1, keepdim=True)
    conj = u * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=q.dtype, device=q.device)
    cols = []
    for j in range(3):
        e = torch.zeros_like(u)
        e[..., j + 1] = 1.0
        cols.append(_hamilton(_hamilton(u, e), conj)[..., 1:])
    return torch.stack(cols, -1)


def test_rotations_of_random_quaternions_equal_their_products(device):
    """In float64 the matrix of a random quaternion (any norm, either sign) is the rotation ``u v u*`` to 1e-12:
    orthonormal with determinant 1; q and -q and c q give the same matrix."""
    gen = torch.Generator().manual_seed(0)
    q = (torch.randn(64, 4, generator=gen, dtype=torch.float64) * 3).to(device)
    R = quaternion_to_matrix(q)
    assert R.shape == (64, 3, 3) and R.dtype == torch.float64
    torch.testing.assert_close(R, _rotation_by_products(q), rtol=0, atol=1e-12)
    eye = torch.eye(3, dtype=q.dtype, device=device).expand(64, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(64, dtype=q.dtype, device=device), rtol=0, atol=1e-12)
    for c in (-1.0, 1e-7, 2.5e5):
        torch.testing.assert_close(quaternion_to_matrix(c * q), R, rtol=0, atol=1e-12)


@pytest.mark.parametrize("scale", [1e-10, 1e-6, 1.0, 1e20, 3e38])
def test_float32_quaternions_of_any_magnitude_give_their_rotation(device, scale):
    """float32 quaternions whose squares would under- or overflow still give their rotation (to float32 rounding),
    down to the norm of 1e-12 below which a quaternion counts as the identity."""
    gen = torch.Generator().manual_seed(1)
    unit = torch.nn.functional.normalize(torch.randn(32, 4, generator=gen, dtype=torch.float64), dim=-1)
    q = (unit * scale).float().to(device)
    want = _rotation_by_products(unit).float().to(device)
    R = quaternion_to_matrix(q)
    assert torch.isfinite(R).all()
    torch.testing.assert_close(R, want, rtol=0, atol=2e-6)


def test_zero_quaternions_give_the_identity_and_batches_keep_their_shape(device):
    """A zero (or below 1e-12) quaternion counts as the identity; leading dimensions are kept."""
    q = torch.zeros(2, 3, 4, device=device)
    q[0, 1] = torch.tensor([0.0, 1e-14, 0.0, 1e-30])
    q[1, 2] = torch.tensor([0.0, 0.0, 0.0, 2.0])  # 180 degrees about z
    R = quaternion_to_matrix(q)
    assert R.shape == (2, 3, 3, 3)
    eye = torch.eye(3, device=device)
    for index in ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1)):
        assert torch.equal(R[index], eye)
    assert torch.equal(R[1, 2], torch.diag(torch.tensor([-1.0, -1.0, 1.0], device=device)))


def test_gradcheck_float64(device):
    gen = torch.Generator().manual_seed(2)
    q = torch.randn(5, 4, generator=gen, dtype=torch.float64).to(device).requires_grad_()
    assert torch.autograd.gradcheck(quaternion_to_matrix, (q,))


def test_gradients_at_the_identity_axes_ties_and_zero(device):
    """float64 gradcheck where components are exactly 0 or tie for the largest (the identity the model starts
    from, half turns, equal components, either sign), and a zero quaternion's gradient is finite and zero."""
    special = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0], [-1.0, 0.0, 0.0, 0.0], [0.5, 0.5, 0.0, 0.0],
                            [1.0, -1.0, 1.0, -1.0], [0.0, 3.0, -3.0, 0.0]], dtype=torch.float64, device=device)
    q = special.clone().requires_grad_()
    assert torch.autograd.gradcheck(quaternion_to_matrix, (q,))
    zero = torch.zeros(3, 4, dtype=torch.float64, device=device, requires_grad=True)
    R = quaternion_to_matrix(zero)
    R.sum().backward()
    assert torch.equal(R, torch.eye(3, dtype=torch.float64, device=device).expand(3, 3, 3))
    assert torch.equal(zero.grad, torch.zeros_like(zero))
