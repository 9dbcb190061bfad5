"""Streaming inference equals batch inference; checkpoints round-trip exactly."""

import os

import pytest
import torch

from stgs.config import STGSConfig
from stgs.data import SyntheticWorld
from stgs.model import STGS
from stgs.streaming import StreamingSTGS, load_checkpoint, save_checkpoint
from stgs_kernels import GridSpec


def world_for(cfg, seed=0):
    grid = GridSpec.from_pc_range(list(cfg.pc_range), cfg.voxel_size)
    return SyntheticWorld(seed=seed, grid=grid, extent=128.0, block=32.0, image_size=cfg.image_size,
                          num_cams=cfg.num_cams)


def as_batch(clip):
    return {k: (v[None] if isinstance(v, torch.Tensor) else [v]) for k, v in clip.items()}


def test_streaming_equals_batch_and_encodes_each_frame_once():
    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    model = STGS(cfg).eval()
    world = world_for(cfg)
    calls = []
    model.encoder.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    stream = StreamingSTGS(model)
    for t in range(3):
        logits = stream.step(as_batch(world.clip(t, 1, scene="a")))
    assert calls == [cfg.num_cams] * 3  # one encoder run per frame
    with torch.no_grad():
        expected = model(as_batch(world.clip(2, cfg.num_frames, scene="a")))["logits"]
    torch.testing.assert_close(logits, expected, rtol=1e-4, atol=1e-4)
    # a new scene starts over: its first frame stands in for its own history
    first = stream.step(as_batch(world.clip(0, 1, scene="b")))
    with torch.no_grad():
        single = as_batch(world.clip(0, 1, scene="b"))
        twice = {k: (torch.cat([v, v], 1) if isinstance(v, torch.Tensor) and k != "labels" else v)
                 for k, v in single.items()}
        torch.testing.assert_close(first, model(twice)["logits"], rtol=1e-4, atol=1e-4)


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    model = STGS(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    path = str(tmp_path / "ck" / "model.pt")
    save_checkpoint(path, model, opt, step=7)
    loaded, state = load_checkpoint(path, optimizer=torch.optim.AdamW(model.parameters(), lr=1e-3))
    assert state == {"step": 7}
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    other = STGSConfig.preset("tiny")
    other.num_blocks = 3
    with pytest.raises(ValueError, match="another config"):
        load_checkpoint(path, config=other)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_checkpoint(str(tmp_path / "junk.pt"))
    # text the unpickler reads as opcodes and fails on with a ValueError of its own
    (tmp_path / "text.pt").write_bytes(b"garbage\n")
    with pytest.raises(ValueError, match="cannot read checkpoint .*text.pt"):
        load_checkpoint(str(tmp_path / "text.pt"))


class _RunsCode:
    """Unpickled in full, this would call ``os.mkdir(path)``."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return os.mkdir, (self.path,)


def test_checkpoint_that_would_run_code_is_refused(tmp_path):
    model = STGS(STGSConfig.preset("tiny"))
    path = str(tmp_path / "evil.pt")
    marker = tmp_path / "ran"
    save_checkpoint(path, model, hook=_RunsCode(str(marker)))
    with pytest.raises(ValueError, match="cannot read checkpoint .*Python objects"):
        load_checkpoint(path)
    assert not marker.exists()


def test_checkpoint_written_before_new_config_keys_keeps_its_behaviour(tmp_path):
    """A config saved before a key existed is read with that key's old behaviour, not today's default:
    e.g. an older nuScenes-preset checkpoint keeps its one-logit empty class instead of silently getting the
    empty Gaussian (same parameter names, another model)."""
    from stgs.config import LEGACY

    cfg = STGSConfig.preset("tiny")
    for k, v in LEGACY.items():
        setattr(cfg, k, v)
    model = STGS(cfg)
    path = str(tmp_path / "old.pt")
    save_checkpoint(path, model)
    payload = torch.load(path, weights_only=False)
    for k in LEGACY:
        del payload["config"][k]  # what a checkpoint of the older code holds
    torch.save(payload, path)
    loaded, _ = load_checkpoint(path)
    assert loaded.config == cfg and loaded.head.empty_mode == "logit"
    assert STGSConfig.from_dict(payload["config"]).empty == "gaussian"  # today's default without legacy
    batch_free = loaded.head.empty_channel(1)
    assert torch.equal(batch_free, model.head.empty_channel(1))


def test_model_streaming_and_layers_work_under_inference_mode():
    """``torch.inference_mode()``, as inference scripts use it: the model's forward, streaming steps and a
    ``SubmanifoldConv3d`` built inside it give what they give under ``torch.no_grad()``."""
    from stgs_kernels import SubmanifoldConv3d

    torch.manual_seed(1)
    cfg = STGSConfig.preset("tiny")
    model = STGS(cfg).eval()
    world = world_for(cfg)
    batch = as_batch(world.clip(2, cfg.num_frames, scene="a"))
    with torch.no_grad():
        want = model(batch)["logits"]
        stream = StreamingSTGS(model)
        want_steps = [stream.step(as_batch(world.clip(t, 1, scene="a"))) for t in range(2)]
    with torch.inference_mode():
        got = model(batch)["logits"]
        stream = StreamingSTGS(model)
        got_steps = [stream.step(as_batch(world.clip(t, 1, scene="a"))) for t in range(2)]
        torch.manual_seed(2)
        layer = SubmanifoldConv3d(4, 5, kernel_size=3, grid_size=0.5, pc_range=(-2, -2, -2, 2, 2, 2))
        means, feats = torch.rand(1, 30, 3) * 3.8 - 1.9, torch.randn(1, 30, 4)
        conv = layer(feats, means)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    for a, b in zip(got_steps, want_steps):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with torch.no_grad():
        torch.testing.assert_close(conv, layer(feats.clone(), means.clone()), rtol=0, atol=0)


@pytest.mark.parametrize("edit,words", [
    (lambda p: p.update(config="tiny"), "config is a str"),
    (lambda p: p["config"].update(num_gaussians="many"), "config does not hold: config: num_gaussians"),
    (lambda p: p.update(state={"step": "3"}), "step is '3'"),
    (lambda p: p.update(state={"step": 2, "losses": None}), "losses are NoneType"),
    (lambda p: p.update(state=[1, 2]), "state is a list"),
    (lambda p: p["model"].pop(next(iter(p["model"]))), "tensors 1 missing"),
    (lambda p: p["model"].update({k: v[:1] for k, v in list(p["model"].items())[:1]}), "1 of another shape"),
    (lambda p: p["model"].update(extra=torch.zeros(2)), r"1 unexpected \(extra\)"),
])
def test_checkpoint_fields_are_typed_when_loaded(tmp_path, edit, words):
    """A checkpoint whose fields were crafted or changed (a config that is no mapping, a step or losses of
    another type, tensors missing, extra or of another shape) is refused with one line naming the field."""
    model = STGS(STGSConfig.preset("tiny"))
    path = str(tmp_path / "c.pt")
    save_checkpoint(path, model, step=2, losses=[1.0, 0.5])
    payload = torch.load(path, weights_only=False)
    edit(payload)
    torch.save(payload, path)
    with pytest.raises(ValueError, match=words) as info:
        load_checkpoint(path)
    assert "\n" not in str(info.value)


def test_cameras_and_poses_are_checked_before_the_encoder_is_queued(monkeypatch):
    """On a GPU a check of the cameras or the poses reads values back, waiting for the work queued before it, so the
    model checks them before it encodes the images and a streaming step checks each new frame before encoding it
    (the model then skips its own checks); a bad camera or pose in a new frame is still refused."""
    from stgs import streaming
    from stgs.model import gatf
    from stgs.model import stgs as stgs_module

    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    model = STGS(cfg).eval()
    world = world_for(cfg)
    events = []
    model.encoder.register_forward_pre_hook(lambda m, i: events.append("encode"))
    for module, name in ((stgs_module, "check_cameras"), (streaming, "check_cameras"), (gatf, "check_rigid"),
                         (streaming, "check_rigid")):
        def noted(*args, _real=getattr(module, name), _name=name, **kwargs):
            events.append(_name)
            return _real(*args, **kwargs)
        monkeypatch.setattr(module, name, noted)
    with torch.no_grad():
        model(as_batch(world.clip(2, cfg.num_frames, scene="a")))
    assert events == ["check_cameras", "check_rigid", "encode"]
    events.clear()
    stream = StreamingSTGS(model)
    for t in range(2):
        stream.step(as_batch(world.clip(t, 1, scene="a")))
    assert events == ["check_cameras", "check_rigid", "encode"] * 2
    bad_camera = as_batch(world.clip(2, 1, scene="a"))
    bad_camera["lidar2img"] = bad_camera["lidar2img"].clone()
    bad_camera["lidar2img"][0, 0, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        stream.step(bad_camera)
    bad_pose = as_batch(world.clip(2, 1, scene="a"))
    bad_pose["lidar2global"] = bad_pose["lidar2global"].clone()
    bad_pose["lidar2global"][0, 0, 0, 0] = 2.0
    with pytest.raises(ValueError, match="rigid"):
        stream.step(bad_pose)
