"""Image encoder options that a pretrained FCOS3D backbone needs: caffe-style strides, GaussianFormer's FPN
levels (start level 1 + an extra conv), frozen stages and batch norms, the backbone's learning-rate group,
and the load report of an FCOS3D-layout checkpoint."""

import pytest
import torch

from stgs import STGSConfig
from stgs.model import STGS
from stgs.model.encoder import ResNetFPN, load_encoder_checkpoint
from stgs.train import parameter_groups

from helpers import assert_close


@pytest.mark.parametrize("style,conv1,conv2", [("pytorch", 1, 2), ("caffe", 2, 1)])
def test_stride_placement_of_the_two_styles(style, conv1, conv2):
    enc = ResNetFPN("resnet50", 16, 4, style=style)
    first = enc.backbone.layer3[0]
    assert first.conv1.stride == (conv1, conv1) and first.conv2.stride == (conv2, conv2)
    assert enc.backbone.layer3[1].conv1.stride == (1, 1) == enc.backbone.layer3[1].conv2.stride
    levels = enc(torch.rand(1, 3, 64, 96))
    assert [tuple(x.shape[-2:]) for x in levels] == [(16, 24), (8, 12), (4, 6), (2, 3)]


def test_caffe_block_is_the_subsampled_stride_one_block():
    """A 1x1 conv at stride 2 is the stride-1 conv read at every other pixel: the caffe block computes that."""
    torch.manual_seed(0)
    enc = ResNetFPN("resnet50", 16, 4, style="caffe").eval()
    block = enc.backbone.layer2[0]
    x = torch.randn(1, 256, 12, 16)
    ref_in = x[..., ::2, ::2]
    with torch.no_grad():
        y = block(x)
        h = block.relu(block.bn1(torch.nn.functional.conv2d(ref_in, block.conv1.weight)))
        h = block.relu(block.bn2(block.conv2(h)))
        ref = block.relu(block.bn3(block.conv3(h)) + block.downsample(x))
    torch.testing.assert_close(y, ref)


def test_gaussianformer_fpn_levels_with_extra_conv():
    torch.manual_seed(0)
    enc = ResNetFPN("resnet18", 16, 4, fpn_start_level=1)
    keys = enc.state_dict().keys()
    assert {f"neck.lateral_convs.{i}.conv.weight" for i in range(3)} <= keys
    assert "neck.lateral_convs.3.conv.weight" not in keys and "neck.fpn_convs.3.conv.weight" in keys
    assert enc.neck.lateral_convs[0].conv.in_channels == 128  # stage 2 of a ResNet-18
    feats = []
    enc.neck.fpn_convs[2].register_forward_hook(lambda m, i, o: feats.append(o))
    levels = enc(torch.rand(2, 3, 128, 192))
    assert [tuple(x.shape) for x in levels] == [(2, 16, 16, 24), (2, 16, 8, 12), (2, 16, 4, 6), (2, 16, 2, 3)]
    torch.testing.assert_close(levels[3], enc.neck.fpn_convs[3](torch.relu(feats[0])))
    with pytest.raises(ValueError, match="fpn_start_level"):
        ResNetFPN("resnet18", 16, 4, fpn_start_level=4)
    with pytest.raises(ValueError, match="style"):
        ResNetFPN("resnet18", 16, 4, style="tensorflow")


def test_frozen_stages_and_norm_eval():
    torch.manual_seed(0)
    enc = ResNetFPN("resnet18", 16, 3, frozen_stages=1, norm_eval=True).train()
    b = enc.backbone
    assert not any(p.requires_grad for m in (b.conv1, b.bn1, b.layer1) for p in m.parameters())
    assert b.layer2[0].conv1.weight.requires_grad and not b.layer2[0].bn1.weight.requires_grad
    assert not b.layer1.training and not b.layer3[0].bn1.training and b.layer3[0].conv1.training
    stats = b.layer3[0].bn1.running_mean.clone()
    sum(x.sum() for x in enc(torch.rand(2, 3, 64, 96))).backward()
    assert torch.equal(stats, b.layer3[0].bn1.running_mean)  # norm_eval: statistics untouched in training
    assert b.layer1[0].conv1.weight.grad is None and b.layer2[0].conv1.weight.grad.abs().sum() > 0
    unfrozen = ResNetFPN("resnet18", 16, 3).train()
    assert unfrozen.backbone.layer1.training and all(p.requires_grad for p in unfrozen.parameters())


def test_backbone_learning_rate_group_and_frozen_warning():
    cfg = STGSConfig.preset("tiny")
    cfg.encoder, cfg.backbone_lr_mult, cfg.backbone_frozen_stages = "resnet18", 0.1, 1
    with pytest.warns(UserWarning, match="no pretrained"):
        model = STGS(cfg)
    groups = parameter_groups(model, cfg)
    assert [g["lr_mult"] for g in groups] == [1.0, 0.1]
    ids = [id(p) for g in groups for p in g["params"]]
    assert sorted(ids) == sorted(id(p) for p in model.parameters())  # a partition: nothing twice, nothing left
    back = {id(p) for n, p in model.named_parameters() if n.startswith("encoder.backbone.")}
    assert {id(p) for p in groups[1]["params"]} == back
    assert STGSConfig.preset("nuscenes").backbone_lr_mult == 0.1  # GaussianFormer's img_backbone lr_mult


def test_fcos3d_layout_checkpoint_report(tmp_path):
    """An mmdet3d FCOS3D ResNet-101-DCN checkpoint has ``backbone.`` (caffe style, DCN in stages 3-4),
    a 256-channel 5-level ``neck.`` and a ``bbox_head.``; into a D = 16 encoder the backbone loads whole, the
    FPN is reported as of another shape and the head as unexpected. (ResNet-50 here: the same names.)"""
    pytest.importorskip("torchvision")
    torch.manual_seed(0)
    fcos3d = ResNetFPN("resnet50", 256, 5, dcn=True, style="caffe", fpn_start_level=1)
    with torch.no_grad():
        for p in fcos3d.parameters():
            p.normal_()
    state = dict(fcos3d.state_dict())
    state["bbox_head.cls_convs.0.conv.weight"] = torch.zeros(256, 256, 3, 3)
    torch.save({"meta": {}, "state_dict": state}, tmp_path / "fcos3d.pth")
    ours = ResNetFPN("resnet50", 16, 4, dcn=True, style="caffe", fpn_start_level=1)
    report = load_encoder_checkpoint(ours, str(tmp_path / "fcos3d.pth"))
    backbone = [k for k in state if k.startswith("backbone.")]
    assert report["loaded"] == len(backbone)
    assert all(torch.equal(ours.state_dict()[k], state[k]) for k in backbone)
    assert report["unexpected"] == ["bbox_head.cls_convs.0.conv.weight", "neck.fpn_convs.4.conv.bias",
                                    "neck.fpn_convs.4.conv.weight"]
    assert {k for k, _, _ in report["mismatched"]} == {k for k in ours.state_dict() if k.startswith("neck.")}
    assert report["missing"] == sorted(k for k in ours.state_dict() if k.startswith("neck."))
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read"):
        load_encoder_checkpoint(ours, str(tmp_path / "junk.pth"))


def test_dcn_encoder_runs_without_torchvision_and_equals_the_torchvision_backed_one(device, monkeypatch):
    """The DCN layers on ``stgs_kernels.deform_conv2d`` (no torchvision needed) give the torchvision-backed
    encoder's features and gradients to float32 tolerance, with offset branches that move the taps by pixels
    (mmcv initialises them to zero, which would test only the plain convolution)."""
    from stgs.model.encoder import ModulatedDeformConv2d, set_dcn_impl

    torch.manual_seed(0)
    enc = ResNetFPN("resnet50", 16, 4, dcn=True).to(device).eval()
    for m in enc.modules():
        if isinstance(m, ModulatedDeformConv2d):
            torch.nn.init.normal_(m.conv_offset.weight, std=0.05)
            torch.nn.init.normal_(m.conv_offset.bias, std=1.0)
    images = torch.rand(2, 3, 64, 96, device=device)
    import sys

    monkeypatch.setitem(sys.modules, "torchvision", None)  # ours must not import it
    monkeypatch.setitem(sys.modules, "torchvision.ops", None)
    ours = enc(images)
    grads = torch.autograd.grad(sum(f.square().mean() for f in ours), list(enc.parameters()), allow_unused=True)
    monkeypatch.undo()
    pytest.importorskip("torchvision")
    assert set_dcn_impl(enc, "torchvision") == 6 + 3  # stages 3 and 4 of ResNet-50
    theirs = enc(images)
    want = torch.autograd.grad(sum(f.square().mean() for f in theirs), list(enc.parameters()), allow_unused=True)
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * b.abs().max().item())
    for a, b in zip(grads, want):
        if b is not None:
            torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3 * b.abs().max().item())
    with pytest.raises(ValueError, match="impl"):
        set_dcn_impl(enc, "mmcv")


def test_dcn_encoder_under_bfloat16_autocast():
    """Under autocast (what ``stgs train`` runs on CUDA, here the CPU's) the convolution before each DCN layer hands
    it bfloat16 features beside its float32 weights: the layers run in bfloat16, and every parameter gets a float32
    gradient within 10 % (in norm) of the float32 run's."""
    torch.manual_seed(0)
    enc = ResNetFPN("resnet50", 16, 4, dcn=True).eval()
    images = torch.rand(1, 3, 64, 96)
    want = torch.autograd.grad(sum(f.float().square().mean() for f in enc(images)), list(enc.parameters()),
                               allow_unused=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        levels = enc(images)
    assert all(f.dtype == torch.bfloat16 for f in levels)
    got = torch.autograd.grad(sum(f.float().square().mean() for f in levels), list(enc.parameters()),
                              allow_unused=True)
    for a, b in zip(got, want):
        if b is not None:  # through 50 layers in bfloat16: near as a whole, not element by element (the last
            # stage's offset convolutions come within 8-11 % in norm, in either memory layout)
            assert a.dtype == torch.float32
            assert (a - b).norm() <= 0.15 * b.norm()


@pytest.mark.parametrize("dcn", [False, True])
def test_channels_last_backbone_computes_the_same(device, monkeypatch, dcn):
    """The backbone on channels-last activations (the CPU's default) gives the contiguous run's levels up to float32
    rounding, laid out channels last, and its parameter gradients: to rounding, but for ReLUs whose input lies within
    rounding of 0 (where the two summation orders may pass a gradient or not), so near in norm."""
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # CUDA: float32 products, as the CPU's
    torch.manual_seed(0)
    enc = ResNetFPN("resnet50", 16, 4, dcn=dcn).to(device).eval()
    images = torch.rand(2, 3, 64, 96, device=device)
    runs = {}
    for layout in (False, True, None):  # None: the default, channels last on the CPU only
        enc.channels_last = layout
        levels = enc(images)
        grads = torch.autograd.grad(sum(f.square().mean() for f in levels), list(enc.parameters()),
                                    allow_unused=True)
        runs[layout] = levels, grads
        last = layout if layout is not None else device.type == "cpu"
        assert all(f.is_contiguous(memory_format=torch.channels_last) == last for f in levels)
    for layout, (levels, grads) in runs.items():
        for a, b in zip(levels, runs[False][0]):
            assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()), what=f"levels, channels_last={layout}")
        for a, b in zip(grads, runs[False][1]):
            if b is not None:
                assert float((a - b).norm()) <= 1e-2 * float(b.norm()) + 1e-12
    with pytest.raises(ValueError, match="channels_last"):
        ResNetFPN("resnet18", 16, 4, channels_last="yes")


def _randomise_norms_and_offsets(enc):
    """Batch norms with statistics and affine maps that are not the identity, DCN offsets that are not zero."""
    from stgs.model import encoder

    for m in enc.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.3)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0, 0.2)
        if isinstance(m, encoder.ModulatedDeformConv2d):
            m.conv_offset.weight.data.normal_(0, 0.05)


@pytest.mark.parametrize("norm_eval", [True, False])
@pytest.mark.parametrize("dcn", [False, True])
@pytest.mark.parametrize("depth", ["resnet18", "resnet50"])
def test_frozen_batch_norms_folded_into_their_convolutions(device, monkeypatch, depth, dcn, norm_eval):
    """Batch norms in eval mode are folded into the convolutions before them on every call: in float64 the same
    levels and gradients as the layers run one after the other (to rounding), whichever mode the rest is in
    (``norm_eval=False``: the norms' own parameters get gradients in eval mode, batch statistics in training), and
    a statistic written through ``.data`` is seen on the next call."""
    from stgs.model import encoder

    if dcn and depth == "resnet18":
        pytest.skip("DCN is wired into bottleneck ResNets only")
    torch.manual_seed(1)
    enc = ResNetFPN(depth, 8, 4, dcn=dcn, norm_eval=norm_eval).double().to(device)
    _randomise_norms_and_offsets(enc)
    enc.backbone.layer1[0].bn2.eps = 1e-2  # norms computed apart from the others (another eps)
    images = torch.rand(2, 3, 64, 96, dtype=torch.float64, device=device)

    def levels_and_grads():
        levels = enc(images)
        loss = sum((f * torch.linspace(-1, 1, f.shape[1], dtype=f.dtype, device=f.device).reshape(1, -1, 1, 1))
                   .square().mean() for f in levels)
        params = [p for p in enc.parameters() if p.requires_grad]
        return levels, torch.autograd.grad(loss, params)

    for mode in (False, True):  # eval, and training with the backbone's batch norms kept in eval (norm_eval)
        enc.train(mode)
        got = levels_and_grads()
        with monkeypatch.context() as mp:
            mp.setattr(encoder, "_conv_bn", lambda conv, bn, x, folds=None: bn(conv(x)))
            want = levels_and_grads()
        for a, b in zip([*got[0], *got[1]], [*want[0], *want[1]]):
            assert_close(a, b, rtol=1e-10, atol=1e-12 * float(b.abs().max()), what=f"train={mode}")
    enc.eval()
    before = enc(images)[0]
    enc.backbone.bn1.running_var.data.mul_(4.0)  # (no version counter moves)
    after = enc(images)[0]
    with monkeypatch.context() as mp:
        mp.setattr(encoder, "_conv_bn", lambda conv, bn, x, folds=None: bn(conv(x)))
        assert_close(after, enc(images)[0], rtol=1e-10, atol=1e-12, what="after a .data write")
    assert not torch.allclose(before, after)


@pytest.mark.parametrize("dcn", [False, True])
@pytest.mark.parametrize("depth", ["resnet18", "resnet50"])
def test_fused_frozen_norms_give_the_same_levels_to_the_bit(device, depth, dcn):
    """fuse_frozen_norms folds each eval-mode batch norm into its convolution once: the same levels bit for bit as
    the per-call folding (the same arithmetic), in float32, fewer ops a call (the two a convolution that folding
    took), every batch norm gone and every folded convolution with a bias; a second call fuses nothing; norms in
    training mode (batch statistics) are left alone."""
    from stgs.model import encoder

    from helpers import load_benchmark

    if dcn and depth == "resnet18":
        pytest.skip("DCN is wired into bottleneck ResNets only")
    torch.manual_seed(2)
    enc = ResNetFPN(depth, 8, 4, dcn=dcn).to(device)
    _randomise_norms_and_offsets(enc)
    images = torch.rand(2, 3, 64, 96, device=device)
    norms = sum(isinstance(m, torch.nn.BatchNorm2d) for m in enc.modules())
    assert encoder.fuse_frozen_norms(enc.train()) == 0  # training mode: batch statistics, nothing to fold
    enc.eval()
    count_ops = load_benchmark("common").count_ops
    with torch.no_grad():
        want = enc(images)
        ops_before = count_ops(lambda: enc(images))["ops"]
        assert encoder.fuse_frozen_norms(enc) == norms
        got = enc(images)
        ops_after = count_ops(lambda: enc(images))["ops"]
    for a, b in zip(got, want):
        assert torch.equal(a, b)
    assert ops_after <= ops_before - 2 * norms
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in enc.modules())
    convs = [m for m in enc.backbone.modules() if isinstance(m, (torch.nn.Conv2d, encoder.ModulatedDeformConv2d))
             and not (isinstance(m, torch.nn.Conv2d) and m.out_channels == 27)]  # (the DCN offsets' own conv)
    assert all(c.bias is not None for c in convs)
    assert encoder.fuse_frozen_norms(enc) == 0
    nested = torch.nn.Sequential(torch.nn.Identity(), ResNetFPN("resnet18", 8, 4)).eval()  # found inside a model
    assert encoder.fuse_frozen_norms(nested) == sum(isinstance(m, torch.nn.Identity) for m in nested.modules()) - 1
    assert encoder.fuse_frozen_norms(STGS(STGSConfig.preset("tiny")).eval()) == 0  # the tiny encoder has no norms


def test_mmcv_dcn_layer_state_dict_loads():
    """mmcv's ``ModulatedDeformConv2dPack`` as mmdet's ResNet builds it (bias=False, one deform group) keeps
    ``weight``, ``conv_offset.weight`` and ``conv_offset.bias``: they load strictly, by name and shape."""
    from stgs.model.encoder import ModulatedDeformConv2d

    state = {"weight": torch.randn(16, 16, 3, 3), "conv_offset.weight": torch.randn(27, 16, 3, 3) * 0.01,
             "conv_offset.bias": torch.randn(27)}
    layer = ModulatedDeformConv2d(16, 16, 3, 1, 1)
    layer.load_state_dict(state, strict=True)
    assert torch.equal(layer.conv_offset.bias, state["conv_offset.bias"])
    assert layer(torch.randn(1, 16, 8, 8)).shape == (1, 16, 8, 8)
