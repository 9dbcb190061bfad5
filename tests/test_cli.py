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
    with pytest.raises(ValueError, match="another config"):
        main(["eval", "synthetic", ckpt, "--quiet", "--device", "cpu"])
