"""The command line and the training loop: demo smoke run, exact resume, learning-rate schedule."""

import json
import os

import torch

from stgs.cli import main
from stgs.config import STGSConfig
from stgs.data import SyntheticDataset
from stgs.train import learning_rate, train


def test_demo_writes_metrics_and_pictures(tmp_path):
    out = str(tmp_path / "demo")
    assert main(["demo", "--out", out, "--steps", "2", "--scenes", "1", "--frames", "3", "--quiet",
                 "--device", "cpu"]) == 0
    for name in ("cameras.png", "occupancy_pred_vs_gt.png", "bev_pred_vs_gt.png", "loss.png", "metrics.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    m = json.load(open(os.path.join(out, "metrics.json")))
    assert 0 <= m["iou"] <= 1 and m["steps"] == 2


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


def test_ablate_command_writes_a_table(tmp_path):
    out = str(tmp_path / "abl")
    assert main(["ablate", "--rows", "baseline,gatf_t3", "--base", "tiny", "--steps", "1", "--scenes", "1",
                 "--frames", "3", "--out", out, "--quiet", "--device", "cpu"]) == 0
    text = open(os.path.join(out, "ablation.md")).read()
    assert "| baseline |" in text and "| gatf_t3 |" in text
    rows = json.load(open(os.path.join(out, "ablation.json")))
    assert [r["row"] for r in rows] == ["baseline", "gatf_t3"] and rows[1]["overrides"]["num_frames"] == 3
