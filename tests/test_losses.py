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


def lovasz_per_class(probs, labels, classes):
    """The loss class by class, as Berman et al. write it: a test-local twin of the batched implementation."""
    losses = []
    for c in range(probs.shape[1]):
        fg = (labels == c).to(probs.dtype)
        if classes == "present" and fg.sum() == 0:
            continue
        errors, perm = torch.sort((fg - probs[:, c]).abs(), descending=True)
        g = fg[perm]
        inter = g.sum() - g.cumsum(0)
        union = g.sum() + (1.0 - g).cumsum(0)
        jac = 1.0 - inter / union
        jac = torch.cat([jac[:1], jac[1:] - jac[:-1]])
        losses.append((errors * jac).sum())
    return torch.stack(losses).mean() if losses else probs.sum() * 0.0


@pytest.mark.parametrize("classes", ["present", "all"])
@pytest.mark.parametrize("N,C,used", [(1, 3, 1), (200, 6, 4), (1000, 18, 18), (37, 5, 2)])
def test_lovasz_all_classes_at_once_equals_class_by_class(classes, N, C, used):
    gen = torch.Generator().manual_seed(N + C)
    logits = torch.randn(N, C, dtype=torch.float64, generator=gen, requires_grad=True)
    labels = torch.randint(0, used, (N,), generator=gen)
    got = lovasz_softmax(logits.softmax(-1), labels, classes)
    exp = lovasz_per_class(logits.softmax(-1), labels, classes)
    assert got.item() == pytest.approx(exp.item(), rel=1e-12, abs=1e-12)
    (g_got,) = torch.autograd.grad(got, logits)
    (g_exp,) = torch.autograd.grad(exp, logits)
    torch.testing.assert_close(g_got, g_exp, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="classes"):
        lovasz_softmax(logits.softmax(-1), labels, "some")
    for bad in (-1, logits.shape[1]):
        wrong = labels.clone()
        wrong[-1] = bad
        with pytest.raises(ValueError, match="labels must lie in"):
            lovasz_softmax(logits.softmax(-1), wrong, classes)


def test_occupancy_loss_equals_masked_definition_and_handles_all_ignored():
    gen = torch.Generator().manual_seed(2)
    logits = torch.randn(2, 18, 5, 4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 18, (2, 5, 4, 3), generator=gen)
    labels[0, :2] = 0  # ignored
    labels[1, :, :2] = 17  # empty: in the cross-entropy, not in the Lovasz term
    out = occupancy_loss(logits, labels)
    flat = logits.movedim(1, -1).reshape(-1, 18)
    lab = labels.reshape(-1)
    keep = lab != 0
    from stgs.losses import GAUSSIANFORMER_CLASS_WEIGHTS
    w = torch.tensor(GAUSSIANFORMER_CLASS_WEIGHTS, dtype=torch.float64)
    ce = torch.nn.functional.cross_entropy(flat[keep], lab[keep], weight=w)
    lk = keep & (lab != 17)
    lov = lovasz_per_class(flat[lk].softmax(-1), lab[lk], "present")
    assert out["ce"].item() == pytest.approx(ce.item(), rel=1e-12)
    assert out["lovasz"].item() == pytest.approx(lov.item(), rel=1e-12)
    # nothing labelled: both terms 0 with finite (zero) gradients
    none = occupancy_loss(logits, torch.zeros_like(labels))
    assert none["ce"].item() == 0.0 and none["lovasz"].item() == 0.0
    none["total"].backward()
    assert torch.isfinite(logits.grad).all() and logits.grad.abs().max() == 0.0


def test_balanced_class_weights_follow_enet_rule():
    from stgs.losses import balanced_class_weights

    w = balanced_class_weights([0, 10, 30, 60])
    f = torch.tensor([0.0, 0.1, 0.3, 0.6], dtype=torch.float64)
    torch.testing.assert_close(torch.tensor(w, dtype=torch.float64), 1.0 / torch.log(1.02 + f))
    assert w[0] > w[1] > w[2] > w[3]  # the rarer, the heavier
    for bad in ([], [1.0, -1.0], [float("nan")], [[1.0]]):
        with pytest.raises(ValueError, match="counts"):
            balanced_class_weights(bad)


def test_balanced_weights_resolved_from_the_training_labels():
    from stgs.config import STGSConfig
    from stgs.losses import balanced_class_weights
    from stgs.model import STGS
    from stgs.train import resolve_class_weights

    cfg = STGSConfig.preset("tiny")
    X, Y, Z = 32, 32, 8
    labels = torch.full((X, Y, Z), 17, dtype=torch.uint8)
    labels[:4] = 11
    labels[4:5, :2] = 0  # ignored: counts nowhere
    data = [{"labels": labels}, {"labels": labels}]
    resolved = resolve_class_weights(STGSConfig(**{**cfg.to_dict(), "class_weights": "balanced"}), data)
    counts = torch.zeros(18, dtype=torch.float64)
    counts[11] = 2 * 4 * Y * Z
    counts[17] = 2 * (X * Y * Z - 4 * Y * Z - 2 * Z)
    assert resolved.class_weights == balanced_class_weights(counts)
    assert resolve_class_weights(cfg, data) is cfg  # only "balanced" is resolved
    model = STGS(STGSConfig(**{**cfg.to_dict(), "class_weights": "balanced"}))
    with pytest.raises(ValueError, match="balanced"):
        model.loss({"logits_per_block": [torch.zeros(1, 18, X, Y, Z)]}, {"labels": labels[None]})


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_lovasz_sort_keys_order_as_the_errors(dtype):
    """The Lovasz term sorts the errors by their bits read as integers: the same order as the floats, for every
    non-negative value (zero, subnormals, inf and NaN, which torch.sort puts above every number)."""
    from stgs.losses import _order_keys

    gen = torch.Generator().manual_seed(7)
    info = torch.finfo(dtype)
    special = torch.tensor([0.0, info.tiny / 4, info.tiny, 1.0, info.max, float("inf"), float("nan")])
    errors = torch.cat([torch.rand(500, generator=gen, dtype=torch.float64) ** 4, special]).to(dtype)
    errors = errors[torch.randperm(errors.numel(), generator=gen)]
    keys = _order_keys(errors)
    assert not keys.dtype.is_floating_point and keys.element_size() == errors.element_size()
    got = errors[torch.sort(keys, descending=True).indices]
    want = torch.sort(errors, descending=True).values
    assert torch.equal(got.isnan(), want.isnan()) and torch.equal(got[~got.isnan()], want[~want.isnan()])


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32, torch.float64])
@pytest.mark.parametrize("N", [1, 507, 40_000])
def test_lovasz_row_order_is_each_rows_descending_sort(dtype, N):
    """The rows' permutations (on the CPU by numpy below 32,768 elements a row, by torch's radix path one row at a
    time from there on) give each row's errors in torch.sort's descending order, NaN first; ties (many here: the
    errors are rounded to few values) in any order, but every index once."""
    from stgs.losses import _descending_order

    gen = torch.Generator().manual_seed(N)
    errors = (torch.rand(3, N, generator=gen, dtype=torch.float64) * 64).round() / 64
    errors[0, :: max(1, N // 5)] = float("nan")
    errors[1, : N // 2] = float("inf")
    errors = errors.to(dtype)
    perm = _descending_order(errors)
    assert perm.dtype == torch.int64 and perm.shape == errors.shape
    assert torch.equal(perm.sort(1).values, torch.arange(N).expand(3, N))
    got = errors.gather(1, perm)
    want = torch.sort(errors, dim=1, descending=True).values
    assert torch.equal(got.isnan(), want.isnan()) and torch.equal(got.nan_to_num(-1.0), want.nan_to_num(-1.0))


def test_loss_benchmark_smoke_run_and_label_grids():
    """benchmarks/loss.py: both label grids of the preset's shape (the scene's few labelled voxels, the random
    grid's many), and a small run times both rows."""
    from stgs.config import STGSConfig

    from helpers import load_benchmark

    bench = load_benchmark("loss")
    cfg = STGSConfig.preset("tiny")
    grids = bench.label_grids(cfg)
    shape = tuple(int((cfg.pc_range[i + 3] - cfg.pc_range[i]) / cfg.voxel_size) for i in range(3))
    for labels in grids.values():
        assert labels.shape == (1, *shape) and labels.dtype == torch.int64
        assert labels.min() >= 0 and labels.max() < 18
    scene_kept = ((grids["scene"] != 0) & (grids["scene"] != 17)).float().mean()
    random_kept = ((grids["random"] != 0) & (grids["random"] != 17)).float().mean()
    assert 0 < scene_kept < 0.5 < random_kept
    leaf, logits = bench.channels_last_logits(shape, "cpu")
    assert logits.shape == (1, 18, *shape) and logits.movedim(1, -1).is_contiguous() and leaf.requires_grad
    out = bench.main(["--preset", "tiny", "--small", "--repeats", "1", "--device", "cpu"])
    assert [r["labels"] for r in out["rows"]] == ["random", "scene"]
    assert all(r["forward_ms"] > 0 and r["forward_backward_ms"] > 0 for r in out["rows"])


def test_occupancy_losses_equal_one_loss_per_logits_with_one_read_back():
    """occupancy_losses gives each logits the loss occupancy_loss gives it, values and gradients bit for bit, and
    finds the Lovasz term's voxels once for all of them (one ``nonzero``: on a GPU one read-back)."""
    from stgs.losses import occupancy_losses

    from helpers import load_benchmark

    gen = torch.Generator().manual_seed(5)
    labels = torch.randint(0, 18, (2, 6, 5, 4), generator=gen)
    labels[0, :2] = 0
    labels[1, :, :2] = 17
    logits = [torch.randn(2, 18, 6, 5, 4, generator=gen, requires_grad=True) for _ in range(3)]
    weights = [float(i % 5 + 1) for i in range(18)]
    got = []

    def losses():
        got.extend(occupancy_losses(logits, labels, class_weights=weights))

    counts = load_benchmark("common").count_ops(losses)
    assert [n for line, n in counts["host_values"].items() if line.startswith("size read back")] == [1]
    for lg, g in zip(logits, got):
        want = occupancy_loss(lg, labels, class_weights=weights)
        for key in ("ce", "lovasz", "total"):
            assert torch.equal(g[key], want[key])
        assert torch.equal(torch.autograd.grad(g["total"], lg)[0], torch.autograd.grad(want["total"], lg)[0])
    assert occupancy_losses([], labels) == []
    with pytest.raises(ValueError, match="do not match"):
        occupancy_losses([logits[0], logits[1][:, :, :3]], labels)
