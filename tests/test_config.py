"""The typed config: every field checked on load, with an error naming the field; old checkpoints load."""

import json

import pytest
import torch

from stgs.config import STGSConfig
from stgs.streaming import load_checkpoint, save_checkpoint


@pytest.mark.parametrize("field,value,words", [
    ("use_gga", "no", "use_gga must be true or false"),
    ("num_gaussians", "many", "num_gaussians must be an integer"),
    ("num_gaussians", 0, r"num_gaussians must be in \[1, 16777216\]"),
    ("num_gaussians", 10 ** 30, r"num_gaussians must be in \[1, 16777216\]"),
    ("num_gaussians", 2.5, "num_gaussians must be an integer"),
    ("lr", "fast", "lr must be a finite number"),
    ("lr", 0, "lr must be > 0"),
    ("embed_dims", -16, r"embed_dims must be in \[1, 8192\]"),
    ("embed_dims", 18, "divisible by num_groups"),
    ("fusion", "sometimes", "fusion must be one of"),
    ("gtff", "both", "gtff must be one of"),
    ("splat_mode", 3, "splat_mode must be one of"),
    ("encoder", "vgg", "encoder must be"),
    ("pc_range", [1, 2], "pc_range must be a list of 6 numbers"),
    ("pc_range", [0, 0, 0, -1, 1, 1], "x0 < x1"),
    ("voxel_size", 0.3, "whole number of voxels"),
    ("image_size", [64.5, 32], r"image_size\[0\] must be an integer"),
    ("scale_range", [0.5, 0.1], "0 < min < max"),
    ("kernel_size", 4, "kernel_size must be odd"),
    ("sigma", float("nan"), "sigma must be a finite number"),
    ("block_order", ["ffn", "dance"], "block_order must be"),
    ("num_frames", 0, r"num_frames must be in \[1, 1024\]"),
    ("extra", [], "extra must be a mapping"),
    ("class_weights", "rare", "class_weights must be one of"),
    ("class_weights", [1.0] * 3, "class_weights must have num_classes = 18 entries"),
    ("class_weights", [1.0] * 17 + [0.0], r"class_weights\[17\] must be > 0"),
    ("class_weights", {}, "class_weights must be 'gaussianformer', 'balanced' or a list"),
])
def test_bad_field_is_named(field, value, words):
    d = {**STGSConfig.preset("tiny").to_dict(), field: value}
    with pytest.raises(ValueError, match=f"config: .*{words}"):
        STGSConfig.from_dict(d)


def test_unknown_key_rejected():
    with pytest.raises(ValueError, match=r"unknown keys \['colour'\]"):
        STGSConfig.from_dict({**STGSConfig.preset("tiny").to_dict(), "colour": "blue"})


@pytest.mark.parametrize("preset", ["nuscenes", "synthetic", "demo", "tiny"])
def test_presets_round_trip_through_json(preset, tmp_path):
    cfg = STGSConfig.preset(preset)
    cfg.to_json(str(tmp_path / "c.json"))
    assert STGSConfig.from_json(str(tmp_path / "c.json")) == cfg
    # JSON turns tuples into lists and whole floats may come back as ints: both are accepted
    d = json.loads(json.dumps(cfg.to_dict()))
    d["voxel_size"] = int(d["voxel_size"]) if d["voxel_size"] == int(d["voxel_size"]) else d["voxel_size"]
    assert STGSConfig.from_dict(d) == cfg


def test_old_checkpoint_without_newer_keys_loads(tmp_path):
    from stgs.config import LEGACY
    from stgs.model import STGS

    cfg = STGSConfig.from_dict({**STGSConfig.preset("tiny").to_dict(), **LEGACY})
    torch.manual_seed(0)
    model = STGS(cfg)
    path = str(tmp_path / "old.pt")
    save_checkpoint(path, model, step=3)
    payload = torch.load(path, weights_only=False)
    payload["config"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in payload["config"].items()
                         if k not in LEGACY}
    torch.save(payload, path)
    loaded, state = load_checkpoint(path)
    assert loaded.config == cfg and state["step"] == 3


@pytest.mark.parametrize("preset", ["nuscenes", "synthetic"])
def test_config_files_are_their_presets(preset):
    import os

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "configs", f"{preset}.json")
    with open(path) as fh:
        saved = json.load(fh)
    assert saved == json.loads(json.dumps(STGSConfig.preset(preset).to_dict()))


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_config_files_duplicate_keys_and_non_mappings_are_named(tmp_path, suffix):
    """A key given twice (which JSON and YAML readers would resolve silently to the last one) and a file whose top
    level is not a mapping of settings are refused with one ``config: ...`` line naming the file."""
    if suffix == ".yaml":
        pytest.importorskip("yaml")
    load = STGSConfig.from_json if suffix == ".json" else STGSConfig.from_yaml
    path = tmp_path / f"cfg{suffix}"
    path.write_text('{"num_gaussians": 300, "lr": 0.001, "num_gaussians": 400}' if suffix == ".json" else
                    "num_gaussians: 300\nlr: 0.001\nnum_gaussians: 400\n")
    with pytest.raises(ValueError, match=r"config: .*cfg.*\['num_gaussians'\] given more than once"):
        load(str(path))
    for top in ("5", "null", '"abc"', "[1, 2]"):
        path.write_text(top)
        with pytest.raises(ValueError, match=r"config: .*cfg.* must hold a mapping of settings"):
            load(str(path))
    path.write_text("{" if suffix == ".json" else "a: [")
    with pytest.raises(ValueError, match=r"config: .*cfg.* is not valid"):
        load(str(path))


def test_the_command_line_takes_a_yaml_config(tmp_path, capsys):
    pytest.importorskip("yaml")
    from stgs.cli import main

    path = tmp_path / "cfg.yaml"
    STGSConfig.preset("tiny").to_yaml(str(path))
    assert main(["train", str(path), "--steps", "1", "--scenes", "1", "--frames", "3", "--out",
                 str(tmp_path / "run"), "--quiet", "--device", "cpu"]) == 0
    path.write_text("num_gaussians: 300\nnum_gaussians: 400\n")
    assert main(["train", str(path), "--steps", "1", "--out", str(tmp_path / "run2"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("stgs: error: config:") and "more than once" in err[-1]
