"""benchmarks/peers.py: its helpers, its peer loading and a smoke run (the peers themselves need CUDA builds)."""

import json
import math
import textwrap

import pytest
import torch

from stgs_kernels import project_points

from helpers import load_benchmark

peers = load_benchmark("peers")


def test_relative_error_sees_differences_and_non_finite_values():
    a = torch.tensor([1.0, 2.0, 4.0])
    assert peers.relative_error(a, a.clone()) == 0.0
    assert peers.relative_error(a + torch.tensor([0.0, 0.0, 0.4]), a) == pytest.approx(0.1)
    assert peers.relative_error(torch.tensor([1.0, float("nan"), 4.0]), a) == math.inf
    assert math.isnan(peers.relative_error(None, a))


def test_torch_projection_matches_project_points():
    """The peer's projection (GaussianFormer's way, in torch) sees what our fused projection sees."""
    from stgs_kernels.testing import surround_lidar2img

    gen = torch.Generator().manual_seed(0)
    pts = (torch.rand(1, 40, 3, 3, generator=gen) - 0.5) * torch.tensor([60.0, 60.0, 6.0])
    cams = surround_lidar2img(1, 6, (90, 160)).float()
    uv, mask = peers.torch_projection(pts, cams, (90, 160))
    pix, vis = project_points(pts, cams, (90, 160))
    assert torch.equal(mask.reshape(vis.shape), vis)
    assert vis.any() and not vis.all()
    want = pix / torch.tensor([160.0, 90.0])
    torch.testing.assert_close(uv.reshape(want.shape)[vis], want[vis], rtol=1e-5, atol=1e-6)


def test_distinct_voxel_means_fill_distinct_voxels():
    grid = peers.grid_for(small=True)
    means, idx = peers.distinct_voxel_means(500, grid)
    assert means.shape == (1, 500, 3) and idx.shape == (500, 3)
    assert len({tuple(v) for v in idx.tolist()}) == 500
    got = ((means[0] - torch.tensor(grid.origin)) / grid.voxel_size).floor().long()
    assert torch.equal(got, idx)


FAKE_LOCALAGG = textwrap.dedent('''
    """A pure-torch stand-in for GaussianFormer's built LocalAggregator, with its documented behaviour."""
    import torch


    class LocalAggregator(torch.nn.Module):
        def __init__(self, scale_multiplier, H, W, D, pc_min, grid_size, inv_softmax=False):
            super().__init__()
            self.mult, self.grid_size = scale_multiplier, grid_size
            self.register_buffer("pc_min", torch.tensor(pc_min, dtype=torch.float))

        def forward(self, pts, means3D, opacities, semantics, scales, cov3D):
            pts, m, a, f, s, inv = (t[0] for t in (pts, means3D, opacities, semantics, scales, cov3D))
            p_int = ((pts - self.pc_min) / self.grid_size).floor()
            m_int = ((m.detach() - self.pc_min) / self.grid_size).floor()
            radii = torch.ceil(s.detach().amax(-1) * self.mult / self.grid_size)
            inside = ((p_int[:, None] - m_int[None]).abs() <= radii[None, :, None]).all(-1)
            u = inv.triu()
            sym = u + u.triu(1).transpose(-1, -2)  # GaussianFormer reads the upper triangle
            d = pts[:, None] - m[None]
            g = torch.exp(-0.5 * torch.einsum("nki,kij,nkj->nk", d, sym, d)) * inside
            return (g * a[None]) @ f
''')


def test_a_peer_is_loaded_from_a_checkout_timed_and_compared(tmp_path):
    package = tmp_path / "model" / "head" / "localagg" / "local_aggregate"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text(FAKE_LOCALAGG)
    found, skipped = peers.load_peers(str(tmp_path))
    assert "localagg" in found
    assert "localagg_prob" in skipped and "daf" in skipped  # not in this checkout: named with the reason
    grid = peers.grid_for(small=True)
    w = dict(peers.ROWS["splat_a"][1], K=3_000)
    row = peers.splat_row(w, grid, torch.device("cpu"), found, repeats=1, small=True)
    assert set(row["impls"]) == {"peer", "compat", "native", "native.gather"}
    assert all(r["forward_ms"] > 0 and r["forward_backward_ms"] > 0 for r in row["impls"].values())
    agreement = row["agreement"]
    assert set(agreement) == {"out:logits", "grad:means3D", "grad:opacities", "grad:semantics", "grad:cov3D"}
    assert all(v < 1e-4 for v in agreement.values()), agreement


def test_a_disagreeing_peer_is_reported(tmp_path):
    package = tmp_path / "model" / "head" / "localagg" / "local_aggregate"
    package.mkdir(parents=True)
    # the same peer, but reading the symmetric part of cov3D: its cov3D gradient splits each off-diagonal term
    (package / "__init__.py").write_text(FAKE_LOCALAGG.replace("u = inv.triu()", "u = (0.5 * (inv + inv.mT)).triu()"))
    found, _ = peers.load_peers(str(tmp_path))
    grid = peers.grid_for(small=True)
    row = peers.splat_row(dict(peers.ROWS["splat_a"][1], K=3_000), grid, torch.device("cpu"), found, 1, True)
    assert row["agreement"]["out:logits"] < 1e-4  # symmetric inputs: the same values
    assert row["agreement"]["grad:cov3D"] > 0.1  # but the gradient's split differs


def test_smoke_run_times_our_rows_without_peers(tmp_path):
    out = tmp_path / "peers.json"
    res = peers.main(["--device", "cpu", "--small", "--repeats", "1", "--rows", "splat_a,prob_a,daf,daf_proj,subm",
                      "--json", str(out)])
    assert out.exists()
    assert set(res["rows"]) == {"splat_a", "prob_a", "daf", "daf_proj", "subm"}
    assert set(res["rows"]["daf_proj"]["impls"]) == {"sample_multiview"}
    assert set(res["rows"]["subm"]["impls"]) == {"SubmanifoldConv3d", "rulebook reused"}
    assert "spconv" in res["skipped"] and "localagg" in res["skipped"]
    with pytest.raises(SystemExit):
        peers.main(["--device", "cpu", "--rows", "splat_z"])


def test_half_rows_time_our_drop_ins_with_half_payloads(tmp_path):
    res = peers.main(["--device", "cpu", "--small", "--repeats", "1", "--rows", "splat_a,daf,daf_proj,subm", "--half"])
    impls = {name: set(row["impls"]) for name, row in res["rows"].items()}
    assert "compat bfloat16" in impls["splat_a"] and "compat.sparse4d bfloat16" in impls["daf"]
    assert "sample_multiview bfloat16" in impls["daf_proj"] and "SubmanifoldConv3d float16" in impls["subm"]
    assert not any("float16" in n or "bfloat16" in n for n in peers.main(
        ["--device", "cpu", "--small", "--repeats", "1", "--rows", "daf"])["rows"]["daf"]["impls"])


def test_host_times_give_each_impl_its_host_time_per_call(tmp_path, capsys):
    res = peers.main(["--device", "cpu", "--small", "--repeats", "1", "--rows", "splat_a", "--host-times"])
    for impl in res["rows"]["splat_a"]["impls"].values():
        for kind in ("forward", "forward_backward"):
            assert impl["host"][kind]["host_ms"] > 0 and impl["host"][kind]["kernel_ms"] is None  # (no GPU here)
    assert "host " in capsys.readouterr().out
    assert "host" not in peers.main(["--device", "cpu", "--small", "--repeats", "1", "--rows", "splat_a"])[
        "rows"]["splat_a"]["impls"]["compat"]


def _impl(fwd, fwd_bwd, mb=None):
    return {"forward_ms": fwd, "forward_backward_ms": fwd_bwd, "forward_backward_peak_extra_mb": mb}


def test_graph_replays_come_last_and_a_failed_capture_is_reported(monkeypatch, capsys):
    """--cuda-graphs: our impls' replays are timed after every row (a failed capture must not touch the eager
    figures or the agreement), each result gains "graphed" (the medians, or why the call could not be captured),
    and a capture that fails does not end the run."""
    def fails(*args):
        raise RuntimeError("operation not permitted when stream is capturing\nCUDA kernel errors ...")

    monkeypatch.setattr(torch.cuda, "synchronize", lambda *args: None)
    monkeypatch.setattr(peers, "measure_graphed", fails)
    assert peers.time_graphed(None, None, "cuda", 1, 1) == {
        "error": "RuntimeError: operation not permitted when stream is capturing"}
    calls = []

    def replays(fwd, fwd_bwd, *args):
        calls.append(fwd)
        if fwd == "bad":
            fails()
        return {"forward_ms": 0.5, "forward_backward_ms": 1.25, "forward_all_ms": [0.5]}

    monkeypatch.setattr(peers, "measure_graphed", replays)
    ok, bad = {"forward_ms": 1.0}, {"forward_ms": 2.0}
    monkeypatch.setitem(peers.PROFILE, "pending", [("additive_25600_compat", ok, "good", None, "cuda", 1, 1),
                                                   ("daf_compat_sparse4d", bad, "bad", None, "cuda", 1, 1)])
    peers.time_pending_graphs()
    assert calls == ["good", "bad"] and peers.PROFILE["pending"] == []
    assert ok["graphed"] == {"forward_ms": 0.5, "forward_backward_ms": 1.25}
    assert bad["graphed"]["error"].startswith("RuntimeError: operation not permitted")
    out = capsys.readouterr().out
    assert "additive_25600_compat" in out and "0.50 /      1.25 ms" in out and "not captured (RuntimeError" in out
    peers.time_pending_graphs()  # nothing pending: prints nothing
    assert capsys.readouterr().out == ""


def test_markdown_table_puts_each_peer_beside_our_drop_in(tmp_path):
    results = {"rows": {
        "splat_a": {"impls": {"peer": _impl(2.0, 4.0, 300.0), "compat": _impl(0.8, 2.5, 99.0),
                              "native": _impl(1.5, 3.0)}},
        "subm": {"impls": {"spconv": _impl(1.6, 8.8), "spconv_triton": _impl(8.0, 13.0),
                           "SubmanifoldConv3d": _impl(1.0, 3.0), "rulebook reused": _impl(0.5, 2.0)}},
        "daf": {"impls": {"compat.sparse4d": _impl(1.1, 8.0)}},
    }}
    lines = peers.markdown_table(results).splitlines()
    assert lines[0].startswith("| row | peer |") and len(lines) == 2 + 2 + 3 + 1
    splat = lines[2]
    assert "2.00 / 4.00 (300 MB)" in splat and "`compat`" in splat and "0.80 / 2.50 (99 MB)" in splat
    assert "2.50x, 1.60x" in splat and "1.00 / 2.00" in splat and splat.endswith("| fwd only |")
    assert "`native`" in lines[3] and "1.50 / 3.00" in lines[3]
    spconv, triton = lines[4], lines[5]
    assert "| spconv |" in spconv and "1.60x, 2.93x" in spconv and spconv.endswith("| fwd+bwd only |")
    assert "| spconv_triton |" in triton and "8.00x, 4.33x" in triton and triton.endswith("| yes |")
    assert "`rulebook reused`" in lines[6]
    assert "(not loaded)" in lines[7] and "`compat.sparse4d`" in lines[7]
    # the same table from a run's JSON, nothing timed
    path = tmp_path / "run.json"
    path.write_text(json.dumps(results))
    assert peers.main(["--from-json", str(path)]) == results


def test_timeline_lists_the_call_in_order_and_the_gpu_idle_time():
    """The marked call's events in time order from its start, the GPU's work up to its end (after the host
    returns) and no further, and the idle time: the gaps before and between kernels, overlaps counted once."""
    ev = [{"ph": "X", "cat": "user_annotation", "name": "timeline_call", "ts": 100.0, "dur": 50.0, "tid": 1},
          {"ph": "X", "cat": "cpu_op", "name": "aten::empty", "ts": 105.0, "dur": 2.0, "tid": 1},
          {"ph": "X", "cat": "cuda_driver", "name": "cuLaunchKernel", "ts": 110.0, "dur": 5.0, "tid": 1},
          {"ph": "X", "cat": "kernel", "name": "k1", "ts": 120.0, "dur": 10.0, "tid": 7},
          {"ph": "X", "cat": "kernel", "name": "k2", "ts": 125.0, "dur": 10.0, "tid": 7},  # overlaps k1
          {"ph": "X", "cat": "kernel", "name": "k3", "ts": 160.0, "dur": 40.0, "tid": 7},  # after the host returns
          {"ph": "X", "cat": "kernel", "name": "later", "ts": 5000.0, "dur": 1.0, "tid": 7},  # another call's
          {"ph": "X", "cat": "cpu_op", "name": "before", "ts": 90.0, "dur": 1.0, "tid": 1},
          {"ph": "i", "cat": "cpu_op", "name": "instant", "ts": 111.0}]
    lines = peers.timeline_lines(ev)
    # GPU work ends at 200 - 100 = 100 us; busy: 120-135 (15) + 160-200 (40) = 55; idle 45
    assert lines[0].startswith("call 50.0 us") and "ends at 100.0 us, busy 55.0 us, idle 45.0 us" in lines[0]
    names = [line.split()[-1] for line in lines[2:]]
    assert names == ["timeline_call", "aten::empty", "cuLaunchKernel", "k1", "k2", "k3"]
    assert lines[3].split()[:2] == ["5.0", "2.0"]
    assert peers.timeline_lines(ev[1:]) == ["no event named 'timeline_call' in the trace"]


def test_smoke_run_writes_timelines(tmp_path):
    peers.main(["--device", "cpu", "--small", "--repeats", "1", "--rows", "splat_a", "--timeline", str(tmp_path)])
    written = sorted(p.name for p in tmp_path.iterdir())
    assert "additive_256_compat.fwd_bwd.timeline.txt" in written and "additive_256_compat.fwd.timeline.txt" in written
    text = (tmp_path / "additive_256_compat.fwd_bwd.timeline.txt").read_text()
    assert text.startswith("call ") and "splat_grid" in text


def test_backward_on_caller_holds_for_the_run_and_is_set_back(tmp_path, monkeypatch):
    """--backward-on-caller: every row is timed with autograd's multithreading off (the backward on the calling
    thread), the run's JSON and Markdown say so, and the caller's setting comes back when the run ends."""
    seen = []
    row = peers.splat_row

    def splat_row(*args):
        seen.append(torch.autograd.is_multithreading_enabled())
        return row(*args)

    monkeypatch.setattr(peers, "splat_row", splat_row)
    out = tmp_path / "peers.json"
    res = peers.main(["--device", "cpu", "--small", "--repeats", "1", "--rows", "splat_a", "--backward-on-caller",
                      "--json", str(out)])
    assert seen == [False] and torch.autograd.is_multithreading_enabled()
    assert res["backward_on_caller"] and json.loads(out.read_text())["backward_on_caller"]
    lines = peers.markdown_table(res).splitlines()
    assert lines[0] == peers.CALLER_NOTE and lines[2].startswith("| row | peer |")
    res = peers.main(["--device", "cpu", "--small", "--repeats", "1", "--rows", "splat_a"])
    assert seen == [False, True] and not res["backward_on_caller"]
    assert peers.markdown_table(res).startswith("| row | peer |")


def test_graphed_ops_rows_agree_with_the_eager_call():
    """--graphed-ops: the call timed again inside ``cuda_graphs`` (here the CPU stand-in), with its difference
    from the eager call, which must be none for the same kernels on the same inputs."""
    from stgs_kernels.testing import cpu_graph_replay

    grid = peers.grid_for(small=True)
    pts, (means, opac, sem, inv_cov), scales = peers.splat_inputs(60, (0.1, 0.4), grid, torch.device("cpu"))
    X, Y, Z = grid.shape
    agg = peers.LocalAggregator(3.0, X, Y, Z, list(grid.origin), grid.voxel_size)

    def fn():
        return agg(pts, means, opac, sem, scales, inv_cov)

    with cpu_graph_replay():
        r = peers.time_graphed_ops(fn, [means, opac, sem, inv_cov], peers.output_grads(fn), torch.device("cpu"),
                                   repeats=2, warmup=1)
    assert r["difference_from_eager"] == 0.0
    assert r["forward_ms"] > 0 and r["forward_backward_ms"] > 0
