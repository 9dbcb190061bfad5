"""The command line and the training loop: demo smoke run, exact resume, learning-rate schedule."""

import argparse
import json
import os

import pytest
import torch

from stgs.cli import main
from stgs.config import STGSConfig
from stgs.data import SyntheticDataset
from stgs.train import learning_rate, train


@pytest.mark.slow
def test_demo_writes_metrics_and_pictures(tmp_path):
    out = str(tmp_path / "demo")
    assert main(["demo", "--out", out, "--steps", "2", "--scenes", "1", "--frames", "3", "--quiet",
                 "--device", "cpu"]) == 0
    for name in ("cameras.png", "occupancy_pred_vs_gt.png", "bev_pred_vs_gt.png", "loss.png", "metrics.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    m = json.load(open(os.path.join(out, "metrics.json")))
    assert 0 <= m["iou"] <= 1 and m["steps"] == 2


@pytest.mark.slow
def test_a_second_demo_reuses_a_finished_run_and_fresh_trains_again(tmp_path, capsys):
    """The same settings in the same --out: the finished run's figures, nothing trained; --fresh, other settings
    or a file missing: trained again."""
    out = str(tmp_path / "demo")
    argv = ["demo", "--out", out, "--steps", "2", "--scenes", "1", "--frames", "3", "--quiet", "--device", "cpu"]
    assert main(argv) == 0
    first = json.load(open(os.path.join(out, "metrics.json")))
    capsys.readouterr()
    stamp = os.path.getmtime(os.path.join(out, "metrics.json"))
    assert main(argv) == 0
    said = capsys.readouterr().out
    assert "holds a finished run" in said and f"IoU {first['iou']:.3f}"[:8] in said and "training" not in said
    assert os.path.getmtime(os.path.join(out, "metrics.json")) == stamp
    for again in (argv + ["--fresh"], argv[:4] + ["3"] + argv[5:]):
        assert main(again) == 0
        assert "training" in capsys.readouterr().out
    os.remove(os.path.join(out, "loss.png"))
    assert main(argv[:4] + ["3"] + argv[5:]) == 0
    assert "training" in capsys.readouterr().out


def test_resume_is_exact(tmp_path):
    cfg = STGSConfig.preset("tiny")
    data = SyntheticDataset(cfg, frames_per_scene=4)
    torch.manual_seed(0)
    straight = train(cfg, data, 4, str(tmp_path / "a"), progress=False, resume=False)
    torch.manual_seed(0)
    first = train(cfg, data, 4, str(tmp_path / "b"), progress=False, resume=False, stop_after=2)
    assert first["step"] == 2
    torch.manual_seed(123)  # a different fresh init must not matter: the checkpoint is loaded
    resumed = train(cfg, data, 4, str(tmp_path / "b"), progress=False, resume=True)
    assert resumed["step"] == 4 and resumed["losses"] == straight["losses"]
    log = [json.loads(line) for line in open(tmp_path / "b" / "train_log.jsonl")]
    assert [r["step"] for r in log] == [1, 2, 3, 4] and [r["loss"] for r in log] == straight["losses"]
    # a fresh run in the same folder starts the log anew; a resume drops lines past its checkpoint
    with open(tmp_path / "b" / "train_log.jsonl", "a") as fh:
        fh.write(json.dumps({"step": 9, "loss": 0.0}) + "\n")
    train(cfg, data, 4, str(tmp_path / "b"), progress=False, resume=True)  # at step 4 already: nothing to do
    assert [json.loads(line)["step"] for line in open(tmp_path / "b" / "train_log.jsonl")] == [1, 2, 3, 4]
    train(cfg, data, 2, str(tmp_path / "b"), progress=False, resume=False)
    assert [json.loads(line)["step"] for line in open(tmp_path / "b" / "train_log.jsonl")] == [1, 2]
    for (k, a), (_, b) in zip(straight["model"].state_dict().items(), resumed["model"].state_dict().items()):
        assert torch.equal(a, b), k


def test_learning_rate_schedule():
    cfg = STGSConfig(warmup_steps=10, lr=1.0)
    assert learning_rate(0, 100, cfg) == 0.1
    assert abs(learning_rate(9, 100, cfg) - 1.0) < 1e-9
    assert learning_rate(99, 100, cfg) < 0.01
    assert learning_rate(55, 100, cfg) < learning_rate(20, 100, cfg)


def test_bfloat16_autocast_step(tmp_path):
    # the mixed-precision path (on by default on CUDA) runs here on the CPU's autocast
    cfg = STGSConfig.preset("tiny")
    torch.manual_seed(0)
    res = train(cfg, SyntheticDataset(cfg, frames_per_scene=3), 2, str(tmp_path), progress=False, amp=True)
    assert len(res["losses"]) == 2 and all(torch.isfinite(torch.tensor(res["losses"])))


def test_training_runs_the_backward_on_its_own_thread(tmp_path, monkeypatch):
    """One process on one device: each step's backward runs with autograd's multithreading off (on the calling
    thread, no hand-over to a CUDA device thread), and the caller's setting is back after the run."""
    from stgs.model import STGS

    seen = []
    loss_of = STGS.loss

    def loss(self, outputs, batch):
        out = loss_of(self, outputs, batch)
        out["total"].register_hook(lambda g: seen.append(torch.autograd.is_multithreading_enabled()))
        return out

    monkeypatch.setattr(STGS, "loss", loss)
    cfg = STGSConfig.preset("tiny")
    train(cfg, SyntheticDataset(cfg, frames_per_scene=3), 2, str(tmp_path), progress=False, resume=False)
    assert seen == [False, False] and torch.autograd.is_multithreading_enabled()


def test_ablate_command_writes_a_table(tmp_path):
    out = str(tmp_path / "abl")
    assert main(["ablate", "--rows", "baseline,gatf_t3", "--base", "tiny", "--steps", "1", "--scenes", "1",
                 "--frames", "3", "--out", out, "--quiet", "--device", "cpu", "--seeds", "0,1"]) == 0
    text = open(os.path.join(out, "ablation.md")).read()
    assert "| baseline | 0 |" in text and "| gatf_t3 | 1 |" in text and text.count("mean +- half range") == 2
    rows = json.load(open(os.path.join(out, "ablation.json")))
    assert [(r["row"], r["seed"]) for r in rows] == [("baseline", 0), ("baseline", 1), ("gatf_t3", 0), ("gatf_t3", 1)]
    assert rows[2]["overrides"]["num_frames"] == 3
    # the training scenes are evaluated too (a held-out / training gap shows memorising)
    assert "train IoU" in text and all(0.0 <= r["train_iou"] <= 1.0 and 0.0 <= r["train_miou"] <= 1.0 for r in rows)


def test_predict_streams_scenes_and_matches_clip_evaluation(tmp_path):
    import numpy as np
    import pytest

    from stgs.train import evaluate

    cfg = STGSConfig.preset("tiny")
    torch.manual_seed(0)
    run = str(tmp_path / "run")
    model = train(cfg, SyntheticDataset(cfg, frames_per_scene=3), 2, run, progress=False)["model"]
    ckpt = os.path.join(run, "last.pt")
    out = str(tmp_path / "pred")
    assert main(["predict", ckpt, "--out", out, "--scenes", "2", "--frames", "4", "--quiet", "--device", "cpu",
                 "--save-logits"]) == 0
    scenes = sorted(os.listdir(out))
    assert "metrics.json" in scenes
    scenes.remove("metrics.json")
    assert len(scenes) == 2 and all(sorted(os.listdir(os.path.join(out, s))) == [f"{f:04d}.npz" for f in range(4)]
                                    for s in scenes)
    # from frame tau - 1 on, the streaming prediction is the one of the clip ending at that frame
    clips = SyntheticDataset(cfg, "val", num_scenes=2, frames_per_scene=4)
    preds = evaluate(model, clips)["predictions"]
    for item, pred in zip((clips[i] for i in range(len(clips))), preds):
        saved = np.load(os.path.join(out, item["scene"], f"{item['frame']:04d}.npz"))
        assert saved["labels"].dtype == np.uint8 and saved["logits"].shape == (18, *pred.shape)
        assert np.array_equal(saved["labels"], pred.numpy())
    assert main(["eval", "tiny", ckpt, "--scenes", "1", "--frames", "3", "--quiet", "--device", "cpu",
                 "--json", str(tmp_path / "m.json")]) == 0
    assert 0 <= json.load(open(tmp_path / "m.json"))["iou"] <= 1
    assert main(["eval", "synthetic", ckpt, "--quiet", "--device", "cpu"]) == 2  # "saved with another config"
    with pytest.raises(ValueError, match="another config"):
        main(["eval", "synthetic", ckpt, "--quiet", "--device", "cpu", "--debug"])


# ----------------------------------------------------------------------------------------------------
# what the command line answers to mistakes, interrupts and repeated runs




def _one_line_error(capsys, argv, status=2):
    with pytest.raises(SystemExit) as e:
        raise SystemExit(main(argv))
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == status, err
    assert len(err) == 1 and err[0].startswith("stgs: error: "), err
    return err[0]


@pytest.mark.parametrize("argv,words", [
    (["train", "tiny", "--steps", "0"], "--steps: must be >= 1"),
    (["train", "tiny", "--ckpt-every", "0"], "--ckpt-every: must be >= 1"),
    (["train", "tiny", "--batch-size", "0"], "--batch-size: must be >= 1"),
    (["train", "tiny", "--scenes", "0"], "--scenes: must be >= 1"),
    (["train", "tiny", "--frames", "1"], "--frames: must be >= 2"),
    (["train", "tiny", "--seed", "-1"], "--seed: must be >= 0"),
    (["train", "tiny", "--device", "gpu"], "--device: must be auto, cpu, cuda"),
    (["predict", "x.pt", "--limit", "-1"], "--limit: must be >= 1"),
    (["demo", "--steps", "ten"], "--steps: must be an integer"),
    (["demo", "--max-minutes", "0"], "--max-minutes: must be a positive"),
    (["ablate", "--seeds", "0,x"], "--seeds: must be a comma list"),
    (["launch"], "invalid choice"),
])
def test_bad_arguments_are_one_line_and_status_2(capsys, argv, words):
    assert words in _one_line_error(capsys, argv)


def test_a_directory_as_checkpoint_names_the_file_meant(capsys, tmp_path):
    """A training's --out, its checkpoints folder, or an empty folder given as the checkpoint: one line, with the
    file meant where there is one."""
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.pt").write_bytes(b"")
    assert f"did you mean {run / 'checkpoints' / 'last.pt'}?" in _one_line_error(capsys, ["eval", "-", str(run)])
    assert f"did you mean {run / 'checkpoints' / 'last.pt'}?" in _one_line_error(
        capsys, ["predict", str(run / "checkpoints"), "--quiet"])
    (tmp_path / "empty").mkdir()
    assert "OUT/checkpoints/last.pt" in _one_line_error(capsys, ["eval", "-", str(tmp_path / "empty")])


def test_expected_failures_are_one_line(capsys, tmp_path, monkeypatch):
    missing = _one_line_error(capsys, ["train", str(tmp_path / "missing.json"), "--quiet"])
    assert "no file" in missing and "nuscenes, synthetic, demo, tiny" in missing and "configs/synthetic.json" in missing
    assert "unknown preset" in _one_line_error(capsys, ["train", "huge", "--quiet"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**STGSConfig.preset("tiny").to_dict(), "use_gga": "no"}))
    assert "use_gga must be true or false" in _one_line_error(capsys, ["train", str(bad), "--quiet"])
    corrupt = tmp_path / "c.pt"
    corrupt.write_bytes(b"not a checkpoint")
    assert "cannot read checkpoint" in _one_line_error(capsys, ["eval", "tiny", str(corrupt), "--quiet"])
    assert "cannot read checkpoint" in _one_line_error(capsys, ["predict", str(corrupt), "--quiet"])
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert "no CUDA GPU" in _one_line_error(capsys, ["train", "tiny", "--device", "cuda", "--quiet"])


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(FileNotFoundError):
        main(["--debug", "train", str(tmp_path / "missing.json"), "--quiet"])
    with pytest.raises(FileNotFoundError):
        main(["train", str(tmp_path / "missing.json"), "--quiet", "--debug"])


def test_ctrl_c_saves_and_exits_130_quietly(capsys, tmp_path, monkeypatch):
    from stgs.model import STGS

    calls = {"n": 0}
    loss = STGS.loss

    def interrupted(self, outputs, batch):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return loss(self, outputs, batch)

    monkeypatch.setattr(STGS, "loss", interrupted)
    out = str(tmp_path / "run")
    assert main(["train", "tiny", "--steps", "5", "--scenes", "1", "--frames", "3", "--out", out, "--quiet",
                 "--device", "cpu"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and "interrupted: checkpoint of step 2" in err
    state = torch.load(os.path.join(out, "last.pt"), weights_only=False)["state"]
    assert state["step"] == 2


def test_same_command_same_run(tmp_path):
    def run(name, seed):
        out = str(tmp_path / name)
        assert main(["train", "tiny", "--steps", "3", "--scenes", "1", "--frames", "3", "--out", out, "--quiet",
                     "--device", "cpu", "--seed", str(seed)]) == 0
        log = [json.loads(line) for line in open(os.path.join(out, "train_log.jsonl"))]
        ckpt = torch.load(os.path.join(out, "last.pt"), weights_only=False)
        return [{k: v for k, v in r.items() if k != "seconds"} for r in log], ckpt

    log_a, ckpt_a = run("a", 0)
    log_b, ckpt_b = run("b", 0)
    log_c, ckpt_c = run("c", 1)
    assert log_a == log_b and ckpt_a["state"] == ckpt_b["state"]
    for k, v in ckpt_a["model"].items():
        assert torch.equal(v, ckpt_b["model"][k]), k
    assert log_c != log_a  # another seed, another initialisation
    assert any(not torch.equal(v, ckpt_c["model"][k]) for k, v in ckpt_a["model"].items())


def test_killed_saves_leave_nothing_behind_and_a_torn_log_line_is_dropped(tmp_path):
    cfg = STGSConfig.preset("tiny")
    data = SyntheticDataset(cfg, frames_per_scene=3)
    out = tmp_path / "run"
    first = train(cfg, data, 3, str(out), progress=False, stop_after=2)
    # what a kill during a save, and one in the middle of a log line, leave behind
    for i in range(3):
        (out / f".last.pt.kill{i}.tmp").write_bytes(b"")
    with open(out / "train_log.jsonl", "a") as fh:
        fh.write('{"step": 3, "lo')
    resumed = train(cfg, data, 3, str(out), progress=False)
    assert resumed["step"] == 3 and resumed["losses"][:2] == first["losses"]
    assert sorted(os.listdir(out)) == [".stgs.lock", "last.pt", "train_log.jsonl"]  # the lock file names nobody
    assert [json.loads(line)["step"] for line in open(out / "train_log.jsonl")] == [1, 2, 3]


@pytest.mark.slow
def test_demo_says_when_the_model_has_not_learned(tmp_path, capsys):
    out = str(tmp_path / "demo")
    assert main(["demo", "--out", out, "--steps", "1", "--scenes", "1", "--frames", "3", "--quiet",
                 "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    m = json.load(open(os.path.join(out, "metrics.json")))
    assert "nan" not in text.lower() and "None" not in text
    assert "null" not in open(os.path.join(out, "metrics.json")).read()
    if m["iou"] == 0:  # one step: every voxel still empty
        assert "has not learned yet" in text and "--steps" in text
        assert m["mstcv"].startswith("undefined")


def test_a_non_finite_loss_stops_training_and_keeps_the_last_good_checkpoint(capsys, tmp_path, monkeypatch):
    """A NaN loss at step 4 stops the run there (status 1, one line naming the step and the checkpoint's step),
    applies no update and saves nothing: ``last.pt`` keeps step 2, the log holds valid JSON lines only. Resuming
    from weights that are NaN stops at the first step and leaves the checkpoint as it was."""
    import json

    from stgs.model import STGS

    calls = {"n": 0}
    loss = STGS.loss

    def nan_at_4(self, outputs, batch):
        calls["n"] += 1
        out = loss(self, outputs, batch)
        return {**out, "total": out["total"] * float("nan")} if calls["n"] == 4 else out

    monkeypatch.setattr(STGS, "loss", nan_at_4)
    out = str(tmp_path / "run")
    argv = ["train", "tiny", "--steps", "6", "--scenes", "1", "--frames", "3", "--out", out, "--quiet", "--device",
            "cpu", "--ckpt-every", "2"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "step 4" in err[0] and "the loss is nan" in err[0] and "keeps step 2" in err[0], err
    ckpt = os.path.join(out, "last.pt")
    assert torch.load(ckpt, weights_only=False)["state"]["step"] == 2
    lines = open(os.path.join(out, "train_log.jsonl")).read().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [1, 2, 3]  # strict JSON: no NaN anywhere
    # weights gone NaN (an earlier run's): the resumed run stops at once and writes nothing
    monkeypatch.setattr(STGS, "loss", loss)
    state = torch.load(ckpt, weights_only=False)
    state["model"] = {k: v * float("nan") if v.is_floating_point() else v for k, v in state["model"].items()}
    torch.save(state, ckpt)
    before = open(ckpt, "rb").read()
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "step 3" in err and "keeps step 2" in err, err
    assert open(ckpt, "rb").read() == before


@pytest.mark.slow
@pytest.mark.parametrize("signame,status", [("SIGTERM", 143), ("SIGHUP", 129)])
def test_sigterm_and_sighup_save_the_checkpoint(tmp_path, signame, status):
    """A real ``stgs train`` process sent SIGTERM (what a cluster scheduler sends before it kills a job) or SIGHUP
    mid-run saves its checkpoint, says so and exits 128 + the signal's number."""
    import signal
    import subprocess
    import sys
    import time

    if not hasattr(signal, signame):
        pytest.skip(f"no {signame} on this platform")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "stgs", "train", "tiny", "--steps", "100000", "--scenes", "1", "--frames", "3",
           "--out", str(out), "--quiet", "--device", "cpu", "--ckpt-every", "100000"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / "train_log.jsonl"
    deadline = time.time() + 240
    def lines():
        return len(log.read_text().splitlines()) if log.exists() else 0

    while time.time() < deadline and proc.poll() is None and lines() < 2:
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(getattr(signal, signame))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == status, err
    assert f"stgs: terminated by {signame}" in err and "checkpoint of step" in err and "Traceback" not in err, err
    step = torch.load(out / "last.pt", weights_only=False)["state"]["step"]
    assert step >= 2 and f"checkpoint of step {step}" in err


@pytest.mark.slow
def test_a_second_run_into_the_same_out_is_refused(tmp_path):
    """Two real ``stgs train`` processes into one ``--out``: the second refuses at once with one line naming the
    first's pid and host (status 2), and the first goes on; once the first has ended, the folder is free again."""
    import signal
    import socket
    import subprocess
    import sys
    import time

    from stgs.runlock import fcntl

    if fcntl is None:
        pytest.skip("runs are not locked on this platform")
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "stgs", "train", "tiny", "--scenes", "1", "--frames", "3", "--out", str(out),
           "--quiet", "--device", "cpu", "--ckpt-every", "100000"]
    first = subprocess.Popen(cmd + ["--steps", "100000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = out / "train_log.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and first.poll() is None and (not log.exists() or not log.read_text()):
        time.sleep(0.2)
    assert first.poll() is None, first.communicate()
    second = subprocess.run(cmd + ["--steps", "3", "--seed", "1"], capture_output=True, text=True, timeout=240)
    assert second.returncode == 2, second.stderr
    lines = second.stderr.strip().splitlines()
    assert len(lines) == 1 and f"pid {first.pid} on {socket.gethostname()}" in lines[0] and "in use" in lines[0]
    steps_before = len(log.read_text().splitlines())
    time.sleep(2)
    assert first.poll() is None and len(log.read_text().splitlines()) >= steps_before  # the first goes on
    first.send_signal(signal.SIGTERM)
    first.communicate(timeout=120)
    third = subprocess.run(cmd + ["--steps", "1"], capture_output=True, text=True, timeout=240)
    assert third.returncode == 0 and "took over" not in third.stderr, third.stderr


def test_a_lock_left_by_a_run_that_is_gone_is_taken_over(tmp_path, capsys):
    """A lock file naming a run that no longer holds the lock (killed with -9) is taken over with a line saying
    so; a run that ends leaves the file naming nobody."""
    from stgs.runlock import LOCK_NAME, fcntl

    if fcntl is None:
        pytest.skip("runs are not locked on this platform")
    out = tmp_path / "run"
    out.mkdir()
    (out / LOCK_NAME).write_text("pid 999999 on elsewhere\n")
    assert main(["train", "tiny", "--steps", "1", "--scenes", "1", "--frames", "3", "--out", str(out), "--quiet",
                 "--device", "cpu"]) == 0
    assert "took over" in capsys.readouterr().err and "pid 999999 on elsewhere" not in (out / LOCK_NAME).read_text()
    assert (out / LOCK_NAME).read_text() == ""


@pytest.mark.slow
def test_os_errors_on_the_output_path_are_one_line_and_status_2(capsys, tmp_path, monkeypatch):
    """An ``--out`` that is a file, and a disk that fills during a save (torch's writer says only
    ``unexpected pos``): one line naming the file and why, status 2, the previous checkpoint as it was."""
    base = ["train", "tiny", "--scenes", "1", "--frames", "3", "--quiet", "--device", "cpu"]
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert main(base + ["--steps", "1", "--out", str(a_file)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("stgs: error:") and "a_file" in err[0], err
    out = tmp_path / "run"
    assert main(base + ["--steps", "2", "--out", str(out), "--ckpt-every", "1"]) == 0
    before = (out / "last.pt").read_bytes()
    capsys.readouterr()
    from stgs import streaming

    def full_disk(payload, path):
        open(path, "wb").write(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 269696 vs 269584")

    monkeypatch.setattr(streaming.torch, "save", full_disk)
    assert main(base + ["--steps", "4", "--out", str(out), "--ckpt-every", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write checkpoint" in err[0] and "last.pt" in err[0] and "MiB free" in err[0]
    assert (out / "last.pt").read_bytes() == before
    assert not [n for n in os.listdir(out) if n.endswith(".tmp")]


@pytest.mark.slow
def test_a_log_line_that_is_not_utf8_is_dropped_on_resume(tmp_path):
    import json

    out = tmp_path / "run"
    argv = ["train", "tiny", "--scenes", "1", "--frames", "3", "--quiet", "--device", "cpu", "--out", str(out),
            "--ckpt-every", "1"]
    assert main(argv + ["--steps", "2"]) == 0
    with open(out / "train_log.jsonl", "ab") as fh:
        fh.write(b'{"step": 3, "loss": \xff\xfe}\n')
    assert main(argv + ["--steps", "3"]) == 0
    assert [json.loads(line)["step"] for line in (out / "train_log.jsonl").read_text().splitlines()] == [1, 2, 3]


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_demo_on_a_missing_gpu_leaves_no_folder_behind(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--device", "cuda", "--out", str(out)]) == 2
    assert not out.exists() and "no CUDA GPU" in capsys.readouterr().err


def test_a_log_that_cannot_be_written_names_its_file(capsys, tmp_path, monkeypatch):
    """A disk that fills while the per-step log is written: one line naming the log file, status 2."""
    import errno

    from stgs import train as train_module

    real = train_module._open_log

    def full(path, step):
        fh = real(path, step)

        class Full:
            name = fh.name

            def write(self, text):
                raise OSError(errno.ENOSPC, "No space left on device")

            def flush(self):
                pass

            def close(self):
                fh.close()
        return Full()

    monkeypatch.setattr(train_module, "_open_log", full)
    out = tmp_path / "run"
    assert main(["train", "tiny", "--steps", "2", "--scenes", "1", "--frames", "3", "--out", str(out), "--quiet",
                 "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "train_log.jsonl" in err[0] and "No space left" in err[0], err


@pytest.mark.parametrize("command", ["demo", "train", "eval", "predict", "ablate"])
def test_help_states_every_default(command, capsys):
    """``stgs <command> --help`` names the default of every option that has one."""
    from stgs.cli import _parser

    parser = _parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    with pytest.raises(SystemExit):
        sub.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for action in sub._actions:
        if action.option_strings and action.default not in (None, False, argparse.SUPPRESS):
            assert f"default: {action.default}" in text or "default" in (action.help or ""), action.dest


def test_eval_of_an_untrained_checkpoint_says_so(capsys, tmp_path, monkeypatch):
    """Metrics of zero (nothing predicted occupied) come with a note naming the checkpoint's training steps."""
    import stgs.train
    from stgs import save_checkpoint
    from stgs.model import STGS

    path = tmp_path / "untrained.pt"
    save_checkpoint(str(path), STGS(STGSConfig.preset("tiny")), step=0)
    zeros = {"iou": 0.0, "miou": 0.0, "per_class": {}, "mstcv": 0.0, "predictions": []}
    monkeypatch.setattr(stgs.train, "evaluate", lambda *a, **k: dict(zeros))
    assert main(["eval", "-", str(path), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "is the checkpoint trained?" in err and "trained 0 steps" in err
    monkeypatch.setattr(stgs.train, "evaluate", lambda *a, **k: {**zeros, "iou": 0.3, "miou": 0.1})
    assert main(["eval", "-", str(path), "--quiet"]) == 0
    assert "is the checkpoint trained?" not in capsys.readouterr().err
