"""Image encoders giving L feature levels of D channels at strides 4, 8, 16, 32, ... (an FPN's output).

``TinyImageEncoder`` is a small conv stack for tests and the synthetic world; ``ResNetFPN`` is the ResNet + FPN
encoder, with DCNv2 on this library's ``deform_conv2d`` (the paper's ResNet-101-DCN).
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from stgs_kernels import deform_conv2d as _deform_conv2d
from stgs_kernels.deform_conv import plan_deform_conv


class TinyImageEncoder(nn.Module):
    """images ``[M, 3, H, W]`` in [0, 1] -> L tensors ``[M, D, H / 4 / 2^l, W / 4 / 2^l]``."""

    def __init__(self, embed_dims: int = 64, num_levels: int = 4, width: int = 32):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, width, 3, 2, 1), nn.ReLU(inplace=True),
                                  nn.Conv2d(width, width, 3, 2, 1), nn.ReLU(inplace=True))
        self.stages = nn.ModuleList([nn.Identity()] + [
            nn.Sequential(nn.Conv2d(width, width, 3, 2, 1), nn.ReLU(inplace=True)) for _ in range(num_levels - 1)])
        self.lateral = nn.ModuleList([nn.Conv2d(width, embed_dims, 1) for _ in range(num_levels)])
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> list:
        x = self.stem((images - self.mean) / self.std)
        levels = []
        for stage, lateral in zip(self.stages, self.lateral):
            x = stage(x)
            levels.append(lateral(x))
        return levels


# ----------------------------------------------------------------------------------------------------
# ResNet + FPN (plain torch; parameter names follow torchvision / mmdet so checkpoints load by name)


def _shortcut(downsample: Optional[nn.Module], x: torch.Tensor, folds: Optional[dict] = None) -> torch.Tensor:
    """A block's identity path: ``x``, or its downsampling (a convolution and a batch norm, folded as
    :func:`_conv_bn` folds them)."""
    if downsample is None:
        return x
    pair = _downsample_pair(downsample)
    return _conv_bn(*pair, x, folds) if pair is not None else downsample(x)


def _foldable(conv: nn.Module, bn: nn.Module) -> bool:
    """Whether ``bn(conv(x))`` is folded into one convolution: a batch norm in eval mode with running statistics
    after a zero-padded ``nn.Conv2d`` or a :class:`ModulatedDeformConv2d` (anything else runs as it is)."""
    plain = isinstance(conv, nn.Conv2d) and conv.padding_mode == "zeros"
    return (not bn.training and isinstance(bn, (nn.BatchNorm2d, nn.SyncBatchNorm)) and bn.running_mean is not None
            and bn.running_var is not None and (plain or isinstance(conv, ModulatedDeformConv2d)))


def _norm_affines(norms: list) -> dict:
    """``{bn: (scale, shift)}``: the per-channel affine map ``bn`` applies in eval mode, for every batch norm of
    ``norms`` at once. Norms alike (dtype, device, eps, which affine parameters) are computed together on their
    concatenated statistics and split after, a dozen ops for a whole backbone instead of several per layer (on
    the GPU each op is a launch and a dispatch of its own); the values are those of one norm at a time."""
    groups: dict = {}
    for bn in norms:
        key = (bn.running_var.dtype, bn.running_var.device, float(bn.eps), bn.weight is not None, bn.bias is not None)
        groups.setdefault(key, []).append(bn)
    out = {}
    for (_, _, eps, has_weight, has_bias), bns in groups.items():
        sizes = [bn.running_var.numel() for bn in bns]
        scale = torch.rsqrt(torch.cat([bn.running_var for bn in bns]) + eps)
        if has_weight:
            scale = scale * torch.cat([bn.weight for bn in bns])
        shift = -torch.cat([bn.running_mean for bn in bns]) * scale
        if has_bias:
            shift = shift + torch.cat([bn.bias for bn in bns])
        out.update(zip(bns, zip(scale.split(sizes), shift.split(sizes))))
    return out


def _conv_bn(conv: nn.Module, bn: nn.Module, x: torch.Tensor, folds: Optional[dict] = None) -> torch.Tensor:
    """``bn(conv(x))``. A batch norm in eval mode (frozen, as ``norm_eval`` keeps the backbone's) is an affine map
    per channel, so it is folded into the convolution's weight and bias on every call: the same function, one
    pass over the activations fewer (nothing is kept between calls, so weight updates are always seen). ``folds``:
    the backbone's maps computed at once by :func:`_norm_affines` for this call (``bn``'s is computed here when it
    is not among them). The two modules' own ``__call__`` (and so their hooks) is skipped then."""
    if not _foldable(conv, bn):
        return bn(conv(x))  # batch statistics, or layers swapped for others: as they are
    scale, shift = folds[bn] if folds is not None and bn in folds else _norm_affines([bn])[bn]
    if conv.bias is not None:
        shift = shift + conv.bias * scale
    weight = conv.weight * scale.reshape(-1, 1, 1, 1)
    if isinstance(conv, ModulatedDeformConv2d):
        return conv(x, weight=weight, bias=shift)
    return nn.functional.conv2d(x, weight, shift, conv.stride, conv.padding, conv.dilation, conv.groups)


def _downsample_pair(downsample: Optional[nn.Module]) -> Optional[tuple]:
    """The (convolution, batch norm) of a block's downsampling, which :func:`_shortcut` folds; None for another
    module (or none)."""
    if isinstance(downsample, nn.Sequential) and len(downsample) == 2:
        return downsample[0], downsample[1]
    return None


class _Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes, planes, stride=1, downsample=None, dcn=False, style="pytorch"):
        super().__init__()
        # mmdet's two styles: "pytorch" strides the 3x3 conv, "caffe" (FCOS3D's checkpoint) the first 1x1
        s1, s2 = (stride, 1) if style == "caffe" else (1, stride)
        self.conv1 = nn.Conv2d(inplanes, planes, 1, s1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = ModulatedDeformConv2d(planes, planes, 3, s2, 1) if dcn else \
            nn.Conv2d(planes, planes, 3, s2, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x, folds: Optional[dict] = None):
        idt = _shortcut(self.downsample, x, folds)
        x = self.relu(_conv_bn(self.conv1, self.bn1, x, folds))
        x = self.relu(_conv_bn(self.conv2, self.bn2, x, folds))
        return self.relu(_conv_bn(self.conv3, self.bn3, x, folds) + idt)

    def norm_pairs(self):
        """The (convolution, batch norm) pairs :meth:`forward` passes to :func:`_conv_bn`."""
        pair = _downsample_pair(self.downsample)
        return [(self.conv1, self.bn1), (self.conv2, self.bn2), (self.conv3, self.bn3)] + ([pair] if pair else [])


class _Basic(nn.Module):
    expansion = 1

    def __init__(self, inplanes, planes, stride=1, downsample=None, dcn=False, style="pytorch"):
        super().__init__()
        if dcn:
            raise ValueError("DCN is only wired into bottleneck ResNets (50/101)")
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x, folds: Optional[dict] = None):
        idt = _shortcut(self.downsample, x, folds)
        x = self.relu(_conv_bn(self.conv1, self.bn1, x, folds))
        return self.relu(_conv_bn(self.conv2, self.bn2, x, folds) + idt)

    def norm_pairs(self):
        """The (convolution, batch norm) pairs :meth:`forward` passes to :func:`_conv_bn`."""
        pair = _downsample_pair(self.downsample)
        return [(self.conv1, self.bn1), (self.conv2, self.bn2)] + ([pair] if pair else [])


_BLOCKS = (_Bottleneck, _Basic)


class _Stage(nn.Sequential):
    """A ResNet stage: its blocks in order, each given the call's folded batch norms (:func:`_norm_affines`);
    a module put in a block's place is called as it is."""

    def forward(self, x, folds: Optional[dict] = None):
        for blk in self:
            x = blk(x, folds) if isinstance(blk, _BLOCKS) else blk(x)
        return x

    def norm_pairs(self):
        """The (convolution, batch norm) pairs of its blocks."""
        return [pair for blk in self if isinstance(blk, _BLOCKS) for pair in blk.norm_pairs()]


class ModulatedDeformConv2d(nn.Module):
    """DCNv2 (mmcv's ``ModulatedDeformConv2dPack`` parameter layout: ``weight``, ``bias`` and ``conv_offset``
    predicting 3 k^2 channels of offsets and masks, so its checkpoints load by name), computed by
    ``stgs_kernels.deform_conv2d``; ``impl="torchvision"`` computes it by ``torchvision.ops.deform_conv2d`` instead
    (the same function, for comparison). Ours forms float32 products at the precision torch gives the convolutions
    around it (``plan_deform_conv(..., as_convolution=True)``: on CUDA TF32 while
    ``torch.backends.cudnn.allow_tf32`` is on, torch's default), torchvision's at its matmul's (float32)."""

    IMPLS = ("stgs", "torchvision")

    def __init__(self, in_channels, out_channels, kernel_size=3, stride=1, padding=1, impl: str = "stgs"):
        super().__init__()
        self.stride, self.padding = stride, padding
        self.impl = impl
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        nn.init.kaiming_uniform_(self.weight, a=1)
        self.register_parameter("bias", None)
        self.conv_offset = nn.Conv2d(in_channels, 3 * kernel_size * kernel_size, kernel_size, stride, padding)
        nn.init.zeros_(self.conv_offset.weight)
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x, weight: Optional[torch.Tensor] = None, bias: Optional[torch.Tensor] = None):
        """``x [M, C_in, H, W]`` -> ``[M, C_out, H', W']``; ``weight`` / ``bias`` in place of the layer's own (a
        batch norm after it folded in), the offsets and mask from its ``conv_offset`` either way."""
        # mmcv's layout: offsets in the first two thirds of conv_offset's channels, the mask logits in the last
        # (its chunk-then-cat of the first two is that slice; the op makes it contiguous as it reads it)
        om = self.conv_offset(x)
        offset, mask = om.split([om.shape[1] // 3 * 2, om.shape[1] // 3], dim=1)
        weight = self.weight if weight is None else weight
        bias = self.bias if bias is None else bias
        if self.impl == "stgs":
            # float32 products at the precision of the convolutions around it (TF32 on CUDA by default); the
            # output in the input's memory format (a channels-last backbone stays so)
            return _deform_conv2d(x, offset, weight, bias, stride=self.stride, padding=self.padding,
                                  mask=mask.sigmoid(), plan=plan_deform_conv(x.device.type, as_convolution=True))
        if self.impl != "torchvision":
            raise ValueError(f"impl must be one of {self.IMPLS}, got {self.impl!r}")
        try:
            from torchvision.ops import deform_conv2d
        except ImportError as e:
            raise ImportError("impl='torchvision' needs torchvision (pip install torchvision)") from e
        out = deform_conv2d(x, offset, weight, bias, stride=self.stride, padding=self.padding, mask=mask.sigmoid())
        # in the input's memory format, as torch's convolutions (and ours) give it
        return out.contiguous(memory_format=_memory_format(x))


def _memory_format(x: torch.Tensor) -> torch.memory_format:
    """``torch.channels_last`` for a 4D tensor laid out so (and not also contiguous), else contiguous."""
    if x.dim() == 4 and not x.is_contiguous() and x.is_contiguous(memory_format=torch.channels_last):
        return torch.channels_last
    return torch.contiguous_format


def set_dcn_impl(module: nn.Module, impl: str) -> int:
    """Set ``impl`` (``"stgs"`` or ``"torchvision"``) on every :class:`ModulatedDeformConv2d` inside ``module``;
    returns how many there are."""
    if impl not in ModulatedDeformConv2d.IMPLS:
        raise ValueError(f"impl must be one of {ModulatedDeformConv2d.IMPLS}, got {impl!r}")
    layers = [m for m in module.modules() if isinstance(m, ModulatedDeformConv2d)]
    for m in layers:
        m.impl = impl
    return len(layers)


RESNETS = {"resnet18": (_Basic, (2, 2, 2, 2)), "resnet50": (_Bottleneck, (3, 4, 6, 3)),
           "resnet101": (_Bottleneck, (3, 4, 23, 3))}


class ResNetFPN(nn.Module):
    """ResNet (18 / 50 / 101; DCNv2 in stages 3-4 with ``dcn=True``, as the paper's ResNet-101-DCN) and an
    FPN giving ``num_levels`` levels of ``embed_dims`` channels, ``[M, D, H/s, W/s]``.

    * ``fpn_start_level`` = 0 (the paper): levels from stages 1-4, strides 4, 8, 16, 32. GaussianFormer's
      nuScenes config uses 1: stages 2-4 (strides 8, 16, 32) and, for the levels beyond the last stage, extra
      3x3 stride-2 convolutions on the previous output after a ReLU (mmdet's ``add_extra_convs="on_output"``,
      ``relu_before_extra_convs=True``), so 4 levels have strides 8 to 64.
    * ``style``: ``"pytorch"`` (stride in the 3x3 conv, torchvision's ResNets) or ``"caffe"`` (stride in the
      first 1x1 conv: the FCOS3D ResNet-101-DCN checkpoint GaussianFormer starts from).
    * ``frozen_stages`` = n > 0 freezes the stem and stages 1..n (no gradients, batch norm in eval mode);
      ``norm_eval=True`` keeps every backbone batch norm in eval mode with frozen affine parameters (both as
      GaussianFormer trains from FCOS3D: ``frozen_stages=1``, ``norm_eval=True``).
    * ``channels_last``: the backbone and neck compute on channels-last activations, on which torch's CPU
      convolutions run faster; the levels come back as ``[M, D, H/s, W/s]`` either way, laid out as computed.
      None (default): so on the CPU. The two layouts sum in different orders, so they agree to float32 rounding,
      except that a ReLU whose input lies within that rounding of 0 may pass its gradient in one and not the
      other (both are gradients of the function there).

    Images: ``[M, 3, H, W]`` RGB in [0, 1], normalised inside with ImageNet mean / std (the same numbers as
    GaussianFormer's ``img_norm_cfg`` on 0-255 images). Parameter names: ``backbone.*`` as torchvision's /
    mmdet's ResNet (``conv1``, ``bn1``, ``layerK.i.convJ``, ``...conv2.conv_offset`` for DCN),
    ``neck.lateral_convs.i.conv`` / ``neck.fpn_convs.i.conv`` as mmdet's FPN (extra convs continue
    ``fpn_convs``).
    """

    def __init__(self, depth: str = "resnet50", embed_dims: int = 128, num_levels: int = 4, dcn: bool = False,
                 style: str = "pytorch", fpn_start_level: int = 0, frozen_stages: int = 0, norm_eval: bool = False,
                 channels_last: Optional[bool] = None):
        super().__init__()
        if channels_last not in (None, True, False):
            raise ValueError(f"channels_last must be None, True or False, got {channels_last!r}")
        self.channels_last = channels_last
        if depth not in RESNETS:
            raise ValueError(f"depth must be one of {sorted(RESNETS)}, got {depth!r}")
        if style not in ("pytorch", "caffe"):
            raise ValueError(f"style must be 'pytorch' or 'caffe', got {style!r}")
        if not 0 <= fpn_start_level <= 3:
            raise ValueError(f"fpn_start_level must be 0..3, got {fpn_start_level}")
        if not 0 <= frozen_stages <= 4:
            raise ValueError(f"frozen_stages must be 0..4, got {frozen_stages}")
        if not 1 <= num_levels <= 6:
            raise ValueError(f"num_levels must be 1..6, got {num_levels}")
        block, layers = RESNETS[depth]
        self.backbone = nn.Module()
        b = self.backbone
        b.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        b.bn1 = nn.BatchNorm2d(64)
        b.relu = nn.ReLU(inplace=True)
        b.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes, channels = 64, []
        for i, (planes, n) in enumerate(zip((64, 128, 256, 512), layers)):
            stride = 1 if i == 0 else 2
            down = None
            if stride != 1 or inplanes != planes * block.expansion:
                down = nn.Sequential(nn.Conv2d(inplanes, planes * block.expansion, 1, stride, bias=False),
                                     nn.BatchNorm2d(planes * block.expansion))
            use_dcn = dcn and i >= 2
            stage = [block(inplanes, planes, stride, down, use_dcn, style)]
            inplanes = planes * block.expansion
            stage += [block(inplanes, planes, 1, None, use_dcn, style) for _ in range(1, n)]
            setattr(b, f"layer{i + 1}", _Stage(*stage))
            channels.append(inplanes)
        self.num_levels, self.start_level = num_levels, fpn_start_level
        self.frozen_stages, self.norm_eval = frozen_stages, norm_eval
        used = channels[fpn_start_level:fpn_start_level + num_levels]
        self.neck = nn.Module()
        self.neck.lateral_convs = nn.ModuleList([_ConvWrap(c, embed_dims, 1) for c in used])
        self.neck.fpn_convs = nn.ModuleList([_ConvWrap(embed_dims, embed_dims, 3) for _ in used] +
                                            [_ConvWrap(embed_dims, embed_dims, 3, stride=2)
                                             for _ in range(num_levels - len(used))])
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1), persistent=False)
        self._freeze()

    def _frozen_modules(self):
        """The modules that stay in eval mode with frozen parameters: the stem and stages 1..frozen_stages,
        and with ``norm_eval`` every backbone batch norm."""
        b = self.backbone
        if self.frozen_stages > 0:
            yield from (b.conv1, b.bn1)
        for i in range(1, self.frozen_stages + 1):
            yield getattr(b, f"layer{i}")
        if self.norm_eval:
            yield from (m for m in b.modules() if isinstance(m, nn.BatchNorm2d))

    def _freeze(self):
        for m in self._frozen_modules():
            for p in m.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True):
        super().train(mode)
        if mode:
            for m in self._frozen_modules():
                m.eval()
        return self

    def norm_pairs(self, stages=None) -> list:
        """The (convolution, batch norm) pairs the backbone passes to :func:`_conv_bn`: the stem's and those of
        ``stages`` (default: all four)."""
        b = self.backbone
        stages = [getattr(b, f"layer{i}") for i in range(1, 5)] if stages is None else stages
        return [(b.conv1, b.bn1), *(pair for stage in stages if isinstance(stage, _Stage)
                                    for pair in stage.norm_pairs())]

    def forward(self, images: torch.Tensor) -> list:
        b = self.backbone
        x = (images - self.mean) / self.std
        channels_last = getattr(self, "channels_last", None)  # (a module pickled before it had the option)
        if channels_last if channels_last is not None else images.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        stages = [getattr(b, f"layer{i + 1}") for i in range(min(4, self.start_level + self.num_levels))]
        # the eval-mode batch norms' affine maps for this call, all at once (then folded layer by layer)
        folds = _norm_affines([bn for conv, bn in self.norm_pairs(stages) if _foldable(conv, bn)])
        x = b.maxpool(b.relu(_conv_bn(b.conv1, b.bn1, x, folds)))
        feats = []
        for stage in stages:
            x = stage(x, folds) if isinstance(stage, _Stage) else stage(x)
            feats.append(x)
        feats = feats[self.start_level:]
        lat = [conv(f) for conv, f in zip(self.neck.lateral_convs, feats)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + nn.functional.interpolate(lat[i], size=lat[i - 1].shape[-2:], mode="nearest")
        outs = [conv(x) for conv, x in zip(self.neck.fpn_convs, lat)]
        for conv in self.neck.fpn_convs[len(lat):]:
            outs.append(conv(nn.functional.relu(outs[-1])))
        return outs


def fuse_frozen_norms(module: nn.Module) -> int:
    """Fold every eval-mode batch norm of the :class:`ResNetFPN` encoders inside ``module`` (an encoder, or the
    whole model) into the convolution before it, once, for inference: each such convolution gets the folded weight
    and a bias, and its batch norm becomes ``nn.Identity``. Returns how many pairs were fused (0 on a second call).

    The outputs stay the same to the bit: the encoder folds the same batch norms the same way on every call (see
    :func:`_conv_bn`); fused, a call skips that work (two ops a convolution, a launch each on a GPU). Batch norms in
    training mode (batch statistics) are left as they are. A fused model's state dict has the convolutions' biases
    and no batch norms, so its checkpoints load into fused models only; training it trains the folded weights, a
    different parametrisation from the batch norm's."""
    fused = 0
    for encoder in [m for m in module.modules() if isinstance(m, ResNetFPN)]:
        pairs = [(conv, bn) for conv, bn in encoder.norm_pairs() if _foldable(conv, bn)]
        # where each batch norm hangs, to put an identity in its place
        parents = {id(child): (parent, name) for parent in encoder.backbone.modules()
                   for name, child in parent.named_children()}
        affines = _norm_affines([bn for _, bn in pairs])
        with torch.no_grad():
            for conv, bn in pairs:
                scale, shift = affines[bn]
                if conv.bias is not None:
                    shift = shift + conv.bias * scale
                trainable = conv.weight.requires_grad
                conv.weight = nn.Parameter(conv.weight * scale.reshape(-1, 1, 1, 1), requires_grad=trainable)
                conv.bias = nn.Parameter(shift.to(conv.weight.dtype), requires_grad=trainable)
                setattr(*parents[id(bn)], nn.Identity())
                fused += 1
    return fused


class _ConvWrap(nn.Module):
    def __init__(self, cin, cout, k, stride=1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, k // 2)

    def forward(self, x):
        return self.conv(x)


def load_encoder_checkpoint(encoder: nn.Module, path: str, prefixes=("img_backbone.", "img_neck.")) -> dict:
    """Load weights by name from a checkpoint file: a state dict, or ``{"state_dict": ...}`` as mmdet writes.
    Keys may be ``backbone.`` / ``neck.`` (an mmdet3d FCOS3D checkpoint) or ``img_backbone.`` / ``img_neck.``
    (the ``r101_dcn_fcos3d_pretrain.pth`` that BEVFormer, SurroundOcc and GaussianFormer load); the latter are
    mapped to the former. Never downloads anything. The file is unpickled in full (``weights_only=False``: mmdet's
    checkpoints carry metadata objects besides the weights), so load only files from a source you trust.

    Returns ``{"loaded": n, "missing": [...], "unexpected": [...], "mismatched": [(key, ckpt_shape,
    own_shape), ...]}``: missing = ours, not in the file (e.g. the FPN when its width differs); unexpected =
    the file's keys that are not ours (e.g. FCOS3D's ``bbox_head``); mismatched = same name, another shape
    (e.g. FCOS3D's 256-channel FPN against D = 128), left at their initial values."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # whatever the unpickler makes of a foreign file (it raises many kinds)
        raise ValueError(f"cannot read checkpoint {path}: {e}") from e
    state = payload.get("state_dict", payload) if isinstance(payload, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} holds no state dict of tensors")
    mapped = {}
    for k, v in state.items():
        for src, dst in zip(prefixes, ("backbone.", "neck.")):
            if k.startswith(src):
                k = dst + k[len(src):]
        mapped[k] = v
    own = encoder.state_dict()
    usable = {k: v for k, v in mapped.items() if k in own and own[k].shape == v.shape}
    mismatched = sorted((k, tuple(v.shape), tuple(own[k].shape)) for k, v in mapped.items()
                        if k in own and own[k].shape != v.shape)
    result = encoder.load_state_dict(usable, strict=False)
    return {"loaded": len(usable), "missing": sorted(result.missing_keys),
            "unexpected": sorted(set(mapped) - set(own)), "mismatched": mismatched}
