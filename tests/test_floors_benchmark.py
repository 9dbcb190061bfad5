"""benchmarks/floors.py: its tap tables and floor kernels against Sparse4D's op (our drop-in) and torch."""

import pytest
import torch

from stgs_kernels.compat.sparse4d import DeformableAggregationFunction

from helpers import load_benchmark

floors = load_benchmark("floors")

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def inputs(R, N, shapes, C, G, device, seed):
    """Sparse4D-layout inputs; a third of the locations near or past the image's edges, some not finite."""
    gen = torch.Generator().manual_seed(seed)
    table = torch.tensor(shapes, dtype=torch.int32)
    sizes = table[:, 0] * table[:, 1]
    start = (sizes.cumsum(0) - sizes).int()
    feat = torch.randn(1, N, int(sizes.sum()), C, generator=gen)
    locs = torch.rand(1, R, N, 2, generator=gen)
    edge = torch.rand(1, R, N, 2, generator=gen) < 0.3
    locs = torch.where(edge, torch.rand(1, R, N, 2, generator=gen) * 0.04 - 0.02
                       + (torch.rand(1, R, N, 2, generator=gen) < 0.5).float(), locs)
    locs[0, 0, 0, 0] = float("nan")
    locs[0, 1, 0, 1] = float("inf")
    weights = torch.rand(1, R, N, len(shapes), G, generator=gen)
    return [t.to(device) for t in (feat, table, start, locs, weights)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("R, N, shapes, C, G", [(37, 3, [(9, 14), (5, 7)], 32, 2), (50, 6, [(6, 10)], 16, 4),
                                                 (64, 2, [(12, 20), (6, 10), (3, 5), (2, 3)], 128, 8)])
def test_taps_kernel_equals_the_op(device, R, N, shapes, C, G):
    feat, table, start, locs, weights = inputs(R, N, shapes, C, G, device, seed=R)
    tap, bw, weight_row, keep = floors.tap_tables(feat, table, start, locs, weights)
    assert tap.shape[0] == int(keep.sum()) > 0 and (tap < 0).any() and (tap >= 0).any()
    row_start = floors.row_starts(keep, R)
    poisoned = torch.full((R, C), float("nan"), device=device)
    got = floors.floor_sums(floors.taps_kernel, feat, tap, bw, weight_row, weights, row_start, R, G, out=poisoned)
    want = DeformableAggregationFunction.apply(feat, table, start, locs, weights)[0]
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    # the reads kernel: the same tap rows summed unweighted
    flat = feat.reshape(-1, C)
    rows = torch.repeat_interleave(torch.arange(R, device=device), row_start.diff().long())
    want_reads = torch.zeros(R, C, device=device).index_add_(
        0, rows, (flat[tap.clamp(min=0).long()] * (tap >= 0)[..., None]).sum(1))
    got_reads = floors.floor_sums(floors.reads_kernel, feat, tap, bw, weight_row, weights, row_start, R, G,
                                  out=torch.full((R, C), float("nan"), device=device))
    torch.testing.assert_close(got_reads, want_reads, rtol=1e-5, atol=1e-5)


def test_taps_kernel_sees_a_changed_tap_weight():
    feat, table, start, locs, weights = inputs(20, 2, [(8, 8)], 16, 2, "cpu", seed=3)
    tap, bw, weight_row, keep = floors.tap_tables(feat, table, start, locs, weights)
    row_start = floors.row_starts(keep, 20)
    base = floors.floor_sums(floors.taps_kernel, feat, tap, bw, weight_row, weights, row_start, 20, 2)
    bw[0, 0] += 0.5
    moved = floors.floor_sums(floors.taps_kernel, feat, tap, bw, weight_row, weights, row_start, 20, 2)
    assert not torch.allclose(base, moved)


def test_smoke_run_reports_counts_and_agreement(tmp_path):
    out = tmp_path / "floors.json"
    results = floors.main(["--device", "cpu", "--small", "--repeats", "1", "--json", str(out)])
    assert out.exists()
    c = results["counts"]
    assert 0 < c["distinct_taps"] <= c["tap_reads"] <= 4 * c["entries"]
    assert c["tap_bytes"] == c["tap_reads"] * c["channels"] * 4
    assert results["taps_vs_op"] < 1e-5
    assert set(results["ms"]) >= {"op", "taps", "reads"} and all(v > 0 for v in results["ms"].values())


def test_floor_kernels_compile_for_cuda(tmp_path):
    """The floor kernels run first on a GPU machine whose minutes are few: their CUDA code must build here."""
    compile_module = load_benchmark("kernel_registers").compile_module
    files = compile_module("floors", str(tmp_path))
    assert any(str(f).endswith(".cubin") for f in files), files
