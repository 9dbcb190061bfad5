"""benchmarks/model.py, amp_training.py and the shared ``--backward-on-caller`` option of the timing scripts."""

import argparse
import json
import sys

import pytest
import torch

from helpers import load_benchmark

common = load_benchmark("common")
model_bench = load_benchmark("model")


def test_backward_thread_follows_the_option_and_sets_the_callers_setting_back():
    p = argparse.ArgumentParser()
    common.backward_thread_argument(p, "the backward")
    assert "--backward-on-caller" in p.format_help()
    for flag, inside in (([], True), (["--backward-on-caller"], False)):
        with common.backward_thread(p.parse_args(flag)):
            assert torch.autograd.is_multithreading_enabled() is inside
        assert torch.autograd.is_multithreading_enabled()
    # a caller that turned it off itself keeps it off after a default run
    with torch.autograd.set_multithreading_enabled(False):
        with common.backward_thread(p.parse_args([])):
            assert torch.autograd.is_multithreading_enabled()
        assert not torch.autograd.is_multithreading_enabled()


def _run_once_instead_of_timing(monkeypatch, record=lambda: None):
    """The benchmark's timing stubbed out: every timed function runs once (``record()`` noted before each)."""
    def once(fn, *_args, **_kwargs):
        record()
        fn()
        return 1.0, [1.0]

    def measure(fwd, fwd_bwd, *_args, **_kwargs):
        once(fwd)
        once(fwd_bwd)
        return {"forward_ms": 1.0, "forward_backward_ms": 2.0, "forward_peak_extra_mb": None,
                "forward_backward_peak_extra_mb": None}

    monkeypatch.setattr(model_bench, "timed", once)
    monkeypatch.setattr(model_bench, "peak_extra_mb", lambda fn, device: None)
    monkeypatch.setattr(model_bench, "measure", measure)


def test_model_benchmark_times_its_training_step_with_the_backward_on_the_caller(tmp_path, monkeypatch):
    """--backward-on-caller: the training step (and every other timed call) runs with autograd's multithreading
    off, the JSON says so, and the process's setting is back on afterwards. The timing itself is stubbed out
    (each timed function runs once, its setting recorded), so the test runs the synthetic model a few times."""
    seen = []
    _run_once_instead_of_timing(monkeypatch, lambda: seen.append(torch.autograd.is_multithreading_enabled()))
    out = tmp_path / "model.json"
    monkeypatch.setattr(sys, "argv", ["model.py", "--preset", "synthetic", "--device", "cpu", "--repeats", "1",
                                      "--backward-on-caller", "--json", str(out)])
    model_bench.main()
    assert seen == [False, False, False]  # the streaming frame, the clip's inference, its training step
    assert json.loads(out.read_text())["backward_on_caller"] is True
    assert torch.autograd.is_multithreading_enabled()


def _run_probed(monkeypatch, tmp_path, record, *options) -> dict:
    """model.py on the tiny preset with ``options``, its timing stubbed out as above and ``record()`` called inside
    every forward of the model; returns its JSON."""
    class Probe(model_bench.STGS):
        def forward(self, *args, **kwargs):
            record()
            return super().forward(*args, **kwargs)

    monkeypatch.setattr(model_bench, "STGS", Probe)
    _run_once_instead_of_timing(monkeypatch)
    out = tmp_path / "model.json"
    monkeypatch.setattr(sys, "argv", ["model.py", "--preset", "tiny", "--device", "cpu", "--repeats", "1", *options,
                                      "--json", str(out)])
    model_bench.main()
    return json.loads(out.read_text())


def test_model_benchmark_times_float32_and_bfloat16_autocast_in_one_run(tmp_path, monkeypatch):
    """--amp both: one row set per precision, the second's model calls under bfloat16 autocast (seen from inside
    the model's forward), both in the JSON's amp_rows; the timing is stubbed out as above."""
    inside = []
    rows = _run_probed(monkeypatch, tmp_path, lambda: inside.append(torch.is_autocast_enabled("cpu")),
                       "--amp", "both")["amp_rows"]
    assert list(rows) == ["float32", "bfloat16 autocast"]
    assert all(r["stgs"]["forward_backward_ms"] == 2.0 for r in rows.values())
    assert inside and not inside[0] and inside[-1]  # float32 calls first, then autocast ones
    assert sorted(set(inside)) == [False, True]


def test_model_benchmark_times_each_row_again_with_graphed_ops(tmp_path, monkeypatch):
    """--graphed-ops N: every row a second time, its calls inside ``stgs_kernels.cuda_graphs(max_instances=N)``
    (seen from inside the model's forward), as a row of its own in the JSON; the timing is stubbed out as above."""
    from stgs_kernels import _graphs

    inside = []
    rows = _run_probed(monkeypatch, tmp_path, lambda: inside.append((_graphs.enabled(),
                                                                      _graphs._settings.max_instances)),
                       "--graphed-ops", "3")["dcn_rows"] or {}
    assert (False, 2) in inside and (True, 3) in inside
    assert inside.index((True, 3)) > inside.index((False, 2))  # the eager rows first
    assert not _graphs.enabled()
    if rows:
        assert "stgs graphed ops" in rows


def test_amp_training_trains_both_ways_and_reports_the_difference(tmp_path):
    """benchmarks/amp_training.py: two runs from one seed (float32, then bfloat16 autocast), each evaluated on the
    same held-out scenes; the JSON has both and their difference."""
    amp = load_benchmark("amp_training")
    out = tmp_path / "amp.json"
    results = amp.main(["--preset", "tiny", "--device", "cpu", "--steps", "2", "--train-scenes", "1",
                        "--val-scenes", "1", "--frames", "2", "--out", str(tmp_path / "runs"), "--json", str(out)])
    saved = json.loads(out.read_text())
    assert list(saved["rows"]) == ["float32", "bfloat16 autocast"]
    a, b = saved["rows"]["float32"], saved["rows"]["bfloat16 autocast"]
    assert saved["iou_difference"] == pytest.approx(b["iou"] - a["iou"])
    assert results["miou_difference"] == pytest.approx(b["miou"] - a["miou"])
    assert a["final_loss"] != b["final_loss"]  # the second run really ran under autocast
    with pytest.raises(SystemExit):
        amp.main(["--steps", "0"])


def test_count_ops_counts_ops_by_file_and_the_ops_on_host_values():
    """count_ops counts every dispatched op once, puts it at its file in the packages (else outside them), and
    lists the ops on host values (a tensor of host numbers, a value read back, a boolean index) with their lines."""
    x = torch.randn(5, requires_grad=True)

    def fn():
        y = (x * 2).sin()
        y[y > 0].sum().backward()
        torch.linalg.solve(torch.eye(2), x[:2].detach())  # its error check reads a value back; solve_ex's has none
        torch.linalg.solve_ex(torch.eye(2), x[:2].detach())
        torch.tensor([1, 2]).repeat_interleave(torch.tensor([2, 1]))  # its size read back (no output_size)
        torch.tensor([1, 2]).repeat_interleave(2)  # none
        return torch.tensor([1.0, 2.0]).sum().item()

    counts = common.count_ops(fn, packages=("tests",))
    assert counts["ops"] == sum(counts["by_file"].values()) >= 9  # mul, sin, gt, index, sum, their backward, ...
    assert list(counts["by_file"]) == ["tests/test_model_benchmark.py"]
    lines = "\n".join(counts["host_values"])
    assert "host numbers to a tensor at tests/test_model_benchmark.py" in lines
    assert "value read back at tests/test_model_benchmark.py" in lines
    assert "boolean index" in lines and "[GPU]" not in lines  # nothing here lives on a GPU
    assert sum(n for line, n in counts["host_values"].items() if "linalg error check" in line) == 1
    assert sum(n for line, n in counts["host_values"].items() if line.startswith("size read back")) == 1
    elsewhere = common.count_ops(fn, packages=("no_such_package",))
    assert elsewhere["by_file"] == {"(outside the packages)": counts["ops"]}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_count_ops_marks_the_copies_between_host_and_gpu():
    """On a GPU the copies each way are marked as waits: a host tensor sent to the GPU and a GPU tensor brought
    back (``.cpu()``, ``.tolist()``)."""
    def fn():
        y = torch.ones(3).cuda() * 2
        y.cpu()
        return y.tolist()

    lines = "\n".join(common.count_ops(fn, packages=("tests",))["host_values"])
    assert "[GPU] host to GPU copy at tests/test_model_benchmark.py" in lines
    assert lines.count("[GPU] GPU to host copy at tests/test_model_benchmark.py") >= 1


def test_model_benchmark_plan_fields_reach_the_ops(tmp_path, monkeypatch):
    """--sample-plan / --dcn-plan: the fields hold for every plan the run makes (the sampling's backward runs the
    vector kernel), are recorded, and a bad field is refused naming the flag."""
    from stgs_kernels import _warp
    from stgs_kernels.sampling import vector_backward_kernels

    used = []
    real = _warp.concrete_kernel
    monkeypatch.setattr(_warp, "concrete_kernel", lambda k, *a, **kw: used.append(k) or real(k, *a, **kw))
    out = tmp_path / "ops.json"
    monkeypatch.setattr(sys, "argv", ["model.py", "--preset", "tiny", "--device", "cpu", "--count-ops",
                                      "--sample-plan", "vector_backward=1", "--sample-plan", "gather_feature_grad=0",
                                      "--dcn-plan", "chunk_bytes=4096", "--json", str(out)])
    model_bench.main()
    got = json.loads(out.read_text())
    assert got["sample_plan"] == ["vector_backward=1", "gather_feature_grad=0"]
    assert got["dcn_plan"] == ["chunk_bytes=4096"]
    assert any(k in used for k in (vector_backward_kernels.sample_vector_backward_kernel,
                                   vector_backward_kernels.sample_vector_geometry_backward_kernel))
    for flag, bad in (("--sample-plan", "vector_backwards=1"), ("--dcn-plan", "chunk_bytes=x")):
        monkeypatch.setattr(sys, "argv", ["model.py", "--preset", "tiny", "--device", "cpu", "--count-ops", flag, bad])
        with pytest.raises(SystemExit):
            model_bench.main()


def test_model_benchmark_counts_the_ops_of_a_frame_and_a_step(tmp_path, monkeypatch, capsys):
    """--count-ops: no timing; the streaming frame's and the training step's op counts printed and written."""
    out = tmp_path / "ops.json"
    monkeypatch.setattr(sys, "argv", ["model.py", "--preset", "tiny", "--device", "cpu", "--count-ops",
                                      "--json", str(out)])
    model_bench.main()
    got = json.loads(out.read_text())
    for row in ("streaming_frame", "training_step"):
        assert got[row]["ops"] == sum(got[row]["by_file"].values()) > 100
    assert got["training_step"]["by_file"]["(outside the packages)"] > 0  # the step's backward
    assert "streaming frame:" in capsys.readouterr().out
