"""The whole model at the tiny preset: shapes, fusion modes, a training step, config round trip."""

import pytest
import torch

from stgs.config import STGSConfig
from stgs.data import SyntheticWorld
from stgs.model import STGS
from stgs_kernels import GridSpec


def tiny_batch(config, seed=0):
    grid = GridSpec.from_pc_range(list(config.pc_range), config.voxel_size)
    world = SyntheticWorld(seed=seed, grid=grid, extent=128.0, block=32.0, image_size=config.image_size,
                           num_cams=config.num_cams)
    clip = world.clip(index=3, num_frames=config.num_frames)
    return {k: (v[None] if isinstance(v, torch.Tensor) else [v]) for k, v in clip.items()}


@pytest.mark.parametrize("fusion", ["none", "tight", "loose", "coupled"])
def test_forward_shapes_for_every_fusion(fusion):
    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    cfg.fusion = fusion
    model = STGS(cfg)
    batch = tiny_batch(cfg)
    out = model(batch)
    grid = model.grid
    assert out["logits"].shape == (1, 18, *grid.shape)
    n_out = cfg.num_blocks + (1 if fusion in ("loose", "coupled") else 0)
    assert len(out["logits_per_block"]) == n_out
    loss = model.loss(out, batch)
    loss["total"].backward()
    assert model.queries.raw.grad is not None and model.encoder.stem[0].weight.grad.abs().sum() > 0
    if fusion in ("tight", "coupled"):
        assert model.gtff[0].weight_mlp[0].weight.grad is not None


@pytest.mark.parametrize("empty", ["logit", "gaussian"])
def test_training_steps_lower_the_loss(empty):
    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    cfg.empty = empty
    model = STGS(cfg)
    batch = tiny_batch(cfg, seed=1)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(6):
        opt.zero_grad()
        loss = model.loss(model(batch), batch)["total"]
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]
    assert model.head.empty.grad is not None and model.head.empty.grad != 0


def test_config_round_trip_and_bad_batches(tmp_path):
    cfg = STGSConfig.preset("tiny")
    cfg.to_json(tmp_path / "c.json")
    assert STGSConfig.from_json(tmp_path / "c.json") == cfg
    with pytest.raises(ValueError, match="unknown"):
        STGSConfig.from_dict({"nope": 1})
    with pytest.raises(ValueError, match="fusion"):
        STGSConfig(fusion="sometimes")
    model = STGS(cfg)
    batch = tiny_batch(cfg)
    bad = dict(batch, images=batch["images"][:, :, :3])
    with pytest.raises(ValueError, match="cameras"):
        model(bad)
    bad = dict(batch, images=batch["images"][..., :16, :])
    with pytest.raises(ValueError, match="images"):
        model(bad)
    cams = batch["lidar2img"].clone()
    cams[0, 0, 2, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        model(dict(batch, lidar2img=cams))


def test_shipped_configs_are_the_presets():
    import os

    root = os.path.join(os.path.dirname(__file__), "..", "configs")
    for name in ("nuscenes", "synthetic"):
        assert STGSConfig.from_json(os.path.join(root, f"{name}.json")) == STGSConfig.preset(name)


def test_resnet_fpn_encoder_and_checkpoint_report(tmp_path):
    from stgs.model.encoder import ResNetFPN, load_encoder_checkpoint

    enc = ResNetFPN("resnet18", 16, 3)
    levels = enc(torch.rand(2, 3, 64, 96))
    assert [tuple(x.shape) for x in levels] == [(2, 16, 16, 24), (2, 16, 8, 12), (2, 16, 4, 6)]
    # an mmdet-style checkpoint: img_backbone./img_neck. prefixes, one extra and one missing tensor
    def renamed(k):
        return "img_backbone." + k[len("backbone."):] if k.startswith("backbone.") else "img_neck." + k[len("neck."):]

    state = {renamed(k): v for k, v in ResNetFPN("resnet18", 16, 3).state_dict().items()}
    state.pop("img_backbone.conv1.weight")
    state["img_backbone.layer9.weight"] = torch.zeros(1)
    torch.save({"state_dict": state}, tmp_path / "ck.pth")
    report = load_encoder_checkpoint(enc, str(tmp_path / "ck.pth"))
    assert report["missing"] == ["backbone.conv1.weight"] and report["unexpected"] == ["backbone.layer9.weight"]
    assert torch.equal(enc.state_dict()["backbone.layer1.0.conv1.weight"], state["img_backbone.layer1.0.conv1.weight"])
    cfg = STGSConfig.preset("tiny")
    cfg.encoder = "resnet18"
    model = STGS(cfg)
    out = model(tiny_batch(cfg))
    assert out["logits"].shape[1] == 18
    with pytest.raises(ValueError, match="encoder"):
        cfg.encoder = "vgg16"
        STGS(cfg)


def test_dcn_encoder():
    pytest.importorskip("torchvision")
    from stgs.model.encoder import ResNetFPN

    enc = ResNetFPN("resnet50", 16, 4, dcn=True)
    assert "backbone.layer3.0.conv2.conv_offset.weight" in enc.state_dict()
    assert len(enc(torch.rand(1, 3, 64, 96))) == 4


@pytest.mark.parametrize("history_grad", [False, True])
def test_history_frames_skip_the_backbone_gradient_by_default(history_grad):
    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    cfg.history_backbone_grad = history_grad
    model = STGS(cfg)
    batch = tiny_batch(cfg)
    images = batch["images"].clone().requires_grad_(True)
    out = model({**batch, "images": images})
    with torch.no_grad():
        same = model(batch)["logits"]
    torch.testing.assert_close(out["logits"], same)  # the values do not depend on the setting
    model.loss(out, batch)["total"].backward()
    assert images.grad[:, -1].abs().sum() > 0
    assert (images.grad[:, :-1].abs().sum() > 0) == history_grad


def test_loss_class_weights_follow_the_config_and_survive_inference_mode():
    """The loss's class weights, made once per config value: a loss first computed under inference_mode does not
    break a training step's backward, and a changed ``config.class_weights`` is used on the next call (each
    the loss ``occupancy_loss`` gives with the weights passed as numbers)."""
    from stgs.losses import occupancy_loss

    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    model = STGS(cfg)
    batch = tiny_batch(cfg)
    with torch.inference_mode():
        model.loss(model(batch), batch)
    out = model(batch)
    model.loss(out, batch)["total"].backward()  # the weights made under inference_mode are plain tensors

    def by_numbers(weights):
        return sum(occupancy_loss(lg.float(), batch["labels"], class_weights=weights, ce_weight=cfg.ce_weight,
                                  lovasz_weight=cfg.lovasz_weight)["total"] for lg in out["logits_per_block"])

    with torch.no_grad():
        assert torch.equal(model.loss(out, batch)["total"], by_numbers(None))
        model.config.class_weights = [float(i + 1) for i in range(18)]
        got = model.loss(out, batch)["total"]
        assert torch.equal(got, by_numbers(model.config.class_weights))
        assert not torch.equal(got, by_numbers(None))


def test_model_touches_host_values_only_where_it_means_to():
    """A training step and a streaming step of the model touch host values (tensors of host numbers, values read
    back, output sizes read back: on CUDA each waits for the GPU) only in the checks made once per batch, the loss's
    one read-back of its Lovasz voxels, and code that reads host tensors on every device (the sampling's level
    shapes; the loss's CPU-only label check and CPU sort). A new host value elsewhere in the model fails here."""
    from stgs.streaming import StreamingSTGS

    from helpers import load_benchmark

    count_ops = load_benchmark("common").count_ops
    allowed = {("stgs/model/gatf.py", "check_rigid"), ("stgs_kernels/sampling/op.py", "_features_layout"),
               ("stgs/losses.py", "occupancy_losses"), ("stgs/losses.py", "lovasz_softmax"),
               ("stgs/losses.py", "_descending_order")}

    def sites(counts):
        """``{(file, function): n}`` of a count's host values (its lines read "what at file:line (function)")."""
        out = {}
        for line, n in counts["host_values"].items():
            where = line.rsplit(" at ", 1)[1]
            key = (where.split(":")[0], where.rsplit("(", 1)[1].rstrip(")"))
            out[key] = out.get(key, 0) + n
        return out

    torch.manual_seed(0)
    cfg = STGSConfig.preset("tiny")
    model = STGS(cfg)
    batch = tiny_batch(cfg)

    def step():
        model.loss(model(batch), batch)["total"].backward()

    step()
    train = sites(count_ops(step))
    assert set(train) <= allowed, set(train) - allowed
    assert train[("stgs/losses.py", "occupancy_losses")] == 1  # one read-back for every block's loss
    stream = StreamingSTGS(model.eval())
    frame = {k: batch[k][:, :1] for k in ("images", "lidar2img", "lidar2global")}
    frame["scene"] = ["a"]
    stream.step(frame)
    with torch.no_grad():
        frame_sites = sites(count_ops(lambda: stream.step(frame)))
    assert set(frame_sites) <= allowed - {("stgs/losses.py", f) for f in ("occupancy_losses", "lovasz_softmax",
                                                                          "_descending_order")}, frame_sites
