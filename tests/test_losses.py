"""Losses: Lovasz-softmax against its definition, the combined occupancy loss."""

import pytest
import torch

from stgs.losses import lovasz_softmax, occupancy_loss


def test_lovasz_equals_jaccard_loss_at_one_hot_predictions():
    # the Lovasz extension agrees with the set function on the vertices of the cube
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        labels = torch.randint(0, 4, (60,), generator=gen)
        pred = torch.randint(0, 4, (60,), generator=gen)
        probs = torch.nn.functional.one_hot(pred, 4).double()
        expected = []
        for c in labels.unique():
            inter = ((pred == c) & (labels == c)).sum()
            union = ((pred == c) | (labels == c)).sum()
            expected.append(1.0 - inter / union)
        assert lovasz_softmax(probs, labels).item() == pytest.approx(torch.stack(expected).double().mean().item())


def test_lovasz_is_zero_when_perfect_and_differentiable():
    labels = torch.tensor([0, 1, 1, 2])
    perfect = torch.nn.functional.one_hot(labels, 3).double()
    assert lovasz_softmax(perfect, labels).item() == 0.0
    logits = torch.randn(50, 5, dtype=torch.float64, requires_grad=True)
    lab = torch.randint(0, 5, (50,))
    assert torch.autograd.gradcheck(lambda x: lovasz_softmax(x.softmax(-1), lab), (logits,))


def test_occupancy_loss_masks_and_weights():
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(1, 18, 4, 4, 2, generator=gen, requires_grad=True)
    labels = torch.randint(0, 18, (1, 4, 4, 2), generator=gen)
    out = occupancy_loss(logits, labels)
    assert set(out) == {"ce", "lovasz", "total"}
    assert out["total"].item() == pytest.approx(10 * out["ce"].item() + out["lovasz"].item())
    # voxels labelled 0 do not matter
    changed = logits.detach().clone()
    changed[0, :, labels[0] == 0] += 5.0
    assert occupancy_loss(changed, labels)["total"].item() == pytest.approx(out["total"].item())
    out["total"].backward()
    assert torch.isfinite(logits.grad).all()
    with pytest.raises(ValueError, match="labels"):
        occupancy_loss(logits, labels[..., :1])
    with pytest.raises(ValueError, match="class_weights"):
        occupancy_loss(logits, labels, class_weights=[1.0] * 3)
