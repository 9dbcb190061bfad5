"""STGSConfig: every model, data and training setting in one dataclass, with the paper's defaults.

Presets: ``"nuscenes"`` (the paper: 25,600 Gaussians, D = 128, 4 blocks, tau = 3, 200 x 200 x 16 grid),
``"synthetic"`` (the synthetic world's model, the ablations' base), ``"demo"`` (``synthetic`` set up to learn
within the minutes of ``stgs demo``) and ``"tiny"`` (for tests). Saved and loaded as
JSON (``to_json`` / ``from_json``), or as YAML when PyYAML is installed (``to_yaml`` / ``from_yaml``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field

FUSIONS = ("none", "loose", "tight", "coupled")
# Keys added after the first checkpoints were written, with the behaviour of the code before them: a saved
# config without one of these keys is read with this value (STGSConfig.from_dict(..., legacy=True)).
LEGACY = dict(empty="logit", backbone_style="pytorch", fpn_start_level=0, backbone_frozen_stages=0,
              backbone_norm_eval=False, backbone_lr_mult=1.0, history_backbone_grad=True)
# the small presets train their encoder from scratch (nothing frozen, full learning rate) and keep the empty
# class as one learnable logit
_SMALL = dict(backbone_style="pytorch", backbone_frozen_stages=0, backbone_norm_eval=False, backbone_lr_mult=1.0,
              empty="logit")


BLOCK_OPS = ("cross_attention", "ffn", "self_encoding", "refine")


def _number(kind, lo=None, hi=None, lo_open=False):
    """A check of one int or float field: its type (bool is no number here) and its range."""
    def check(name, v):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) if kind is float else \
            isinstance(v, int) and not isinstance(v, bool)
        if not ok or (kind is float and not math.isfinite(v)):
            raise ValueError(f"config: {name} must be {'a finite number' if kind is float else 'an integer'}, "
                             f"got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo) or hi is not None and v > hi:
            rng = (f"> {lo}" if lo_open else f">= {lo}") if hi is None else f"in [{lo}, {hi}]"
            raise ValueError(f"config: {name} must be {rng}, got {v!r}")
        return kind(v)
    return check


def _choice(*allowed):
    def check(name, v):
        if not isinstance(v, str) or (allowed and v not in allowed):
            want = f"one of {allowed}" if allowed else "a string"
            raise ValueError(f"config: {name} must be {want}, got {v!r}")
        return v
    return check


def _flag(name, v):
    if not isinstance(v, bool):
        raise ValueError(f"config: {name} must be true or false, got {v!r}")
    return v


def _numbers(n, kind, positive=False, hi=None):
    def check(name, v):
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise ValueError(f"config: {name} must be a list of {n} numbers, got {v!r}")
        item = _number(kind, 0, hi, lo_open=True) if positive else _number(kind, hi=hi)
        return tuple(item(f"{name}[{i}]", x) for i, x in enumerate(v))
    return check


def _block_order(name, v):
    if not isinstance(v, (list, tuple)) or not v or any(op not in BLOCK_OPS for op in v):
        raise ValueError(f"config: {name} must be a non-empty list of {BLOCK_OPS}, got {v!r}")
    return tuple(v)


def _class_weights(name, v):
    if isinstance(v, str):
        return _choice("gaussianformer", "balanced")(name, v)
    if not isinstance(v, (list, tuple)) or not v:
        raise ValueError(f"config: {name} must be 'gaussianformer', 'balanced' or a list of positive numbers, "
                         f"got {v!r}")
    return tuple(_number(float, 0, lo_open=True)(f"{name}[{i}]", x) for i, x in enumerate(v))


def _mapping(name, v):
    if not isinstance(v, dict):
        raise ValueError(f"config: {name} must be a mapping, got {v!r}")
    return v


MAX_GAUSSIANS = 2 ** 24  # Gaussians a model may hold at most (GaussianFormer's largest configs hold 144,000)
# how each field is checked (type, range, allowed values) when a config is made or loaded
_FIELDS = dict(
    pc_range=_numbers(6, float), voxel_size=_number(float, 0, lo_open=True), num_classes=_number(int, 2, 4096),
    num_cams=_number(int, 1, 64), image_size=_numbers(2, int, positive=True, hi=16384), encoder=_choice(),
    pretrained=_choice(),
    backbone_style=_choice("caffe", "pytorch"), fpn_start_level=_number(int, 0, 1),
    backbone_frozen_stages=_number(int, 0, 4), backbone_norm_eval=_flag,
    backbone_lr_mult=_number(float, 0), num_gaussians=_number(int, 1, MAX_GAUSSIANS), embed_dims=_number(int, 1, 8192),
    num_blocks=_number(int, 1, 256), num_levels=_number(int, 1, 16), num_groups=_number(int, 1, 8192),
    num_points=_number(int, 1, 1024), scale_range=_numbers(2, float, positive=True), kernel_size=_number(int, 1, 15),
    self_encoding=_flag, use_gga=_flag, use_vga=_flag, block_order=_block_order,
    splat_mode=_choice("additive", "probabilistic"), sigma=_number(float, 0, lo_open=True),
    empty_logit=_number(float), empty=_choice("gaussian", "logit"), empty_mean=_numbers(3, float),
    empty_scale=_numbers(3, float, positive=True), num_frames=_number(int, 1, 1024), fusion=_choice(*FUSIONS),
    gtff=_choice("paper", "history"), history_backbone_grad=_flag, ce_weight=_number(float, 0),
    lovasz_weight=_number(float, 0), class_weights=_class_weights, lr=_number(float, 0, lo_open=True),
    weight_decay=_number(float, 0),
    warmup_steps=_number(int, 0), grad_clip=_number(float, 0, lo_open=True), extra=_mapping,
)


def _checked(name, value):
    value = _FIELDS[name](name, value)
    if name == "kernel_size" and value % 2 == 0:
        raise ValueError(f"config: kernel_size must be odd, got {value}")
    return value


def _settings(data, path: str) -> dict:
    """``data`` read from a config file: it must be a mapping of settings (``ValueError`` otherwise)."""
    if not isinstance(data, dict):
        raise ValueError(f"config: {path} must hold a mapping of settings (name: value), got "
                         f"{type(data).__name__} {data!r}"[:200])
    return data


@dataclass
class STGSConfig:
    """Every setting of the model, its data and its training (``STGSConfig.preset(name)``, ``to_yaml`` /
    ``from_yaml``); each field is checked when set."""

    # scene
    pc_range: tuple = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
    voxel_size: float = 0.5
    num_classes: int = 18
    # cameras and images
    num_cams: int = 6
    image_size: tuple = (864, 1600)
    encoder: str = "resnet101-dcn"  # "tiny", "resnet18", "resnet50", "resnet101", "resnet101-dcn" (the paper's)
    pretrained: str = ""  # a local backbone checkpoint (e.g. FCOS3D's ResNet-101-DCN); never downloaded
    backbone_style: str = "caffe"  # ResNet stride placement: "caffe" (FCOS3D's checkpoint) or "pytorch" (torchvision's)
    fpn_start_level: int = 0  # 0: strides 4-32 (the paper); 1: 8-64 with an extra conv (GaussianFormer's config)
    backbone_frozen_stages: int = 1  # stem + stage 1 frozen, as GaussianFormer fine-tunes FCOS3D
    backbone_norm_eval: bool = True  # backbone batch norms frozen, as GaussianFormer
    backbone_lr_mult: float = 0.1  # backbone learning rate = lr * this (GaussianFormer's img_backbone lr_mult)
    # Gaussians and blocks
    num_gaussians: int = 25_600
    embed_dims: int = 128
    num_blocks: int = 4
    num_levels: int = 4
    num_groups: int = 4
    num_points: int = 9
    scale_range: tuple = (0.08, 0.64)
    kernel_size: int = 5
    self_encoding: bool = True  # every block but the first, as GaussianFormer
    use_gga: bool = True
    use_vga: bool = True
    block_order: tuple = ("cross_attention", "ffn", "self_encoding", "refine")
    splat_mode: str = "additive"
    sigma: float = 3.0
    empty_logit: float = 2.0  # initial logit of the empty class: an untrained model predicts "empty" (most voxels)
    empty: str = "gaussian"  # GaussianFormer's scene-sized empty Gaussian (its nuScenes config), or "logit"
    empty_mean: tuple = (0.0, 0.0, -1.0)  # the empty Gaussian (GaussianFormer's nuScenes values)
    empty_scale: tuple = (100.0, 100.0, 8.0)
    # temporal fusion
    num_frames: int = 3  # tau; 1 is the single-frame model
    fusion: str = "tight"
    gtff: str = "paper"
    history_backbone_grad: bool = False  # False: history frames go through the backbone without gradient
    # losses
    ce_weight: float = 10.0
    lovasz_weight: float = 1.0
    # cross-entropy class weights: GaussianFormer's for nuScenes, "balanced" (1 / ln(1.02 + f_c) of the training
    # labels' class frequencies f_c, ENet's rule; resolved to a list by stgs.train.train) or num_classes numbers
    class_weights: object = "gaussianformer"
    # training
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_steps: int = 500
    grad_clip: float = 35.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            setattr(self, f.name, _checked(f.name, getattr(self, f.name)))
        if self.embed_dims % self.num_groups:
            raise ValueError(f"config: embed_dims {self.embed_dims} must be divisible by num_groups {self.num_groups}")
        lo, hi = self.scale_range
        if not 0 < lo < hi:
            raise ValueError(f"config: scale_range must be (min, max) with 0 < min < max, got {self.scale_range}")
        if not all(self.pc_range[i] < self.pc_range[i + 3] for i in range(3)):
            raise ValueError(f"config: pc_range must be [x0, y0, z0, x1, y1, z1] with x0 < x1 etc., "
                             f"got {self.pc_range}")
        extent = [(self.pc_range[i + 3] - self.pc_range[i]) / self.voxel_size for i in range(3)]
        if any(abs(n - round(n)) > 1e-6 for n in extent):
            raise ValueError(f"config: every extent of pc_range {self.pc_range} must be a whole number of voxels of "
                             f"voxel_size {self.voxel_size}")
        depth, _, dcn = self.encoder.partition("-")
        if self.encoder != "tiny" and (depth not in ("resnet18", "resnet50", "resnet101") or dcn not in ("", "dcn")):
            raise ValueError(f"config: encoder must be tiny, resnet18, resnet50, resnet101 or one of them + '-dcn', "
                             f"got {self.encoder!r}")
        if isinstance(self.class_weights, tuple) and len(self.class_weights) != self.num_classes:
            raise ValueError(f"config: class_weights must have num_classes = {self.num_classes} entries, got "
                             f"{len(self.class_weights)}")
        if self.empty == "gaussian" and self.splat_mode != "additive":
            raise ValueError("config: empty='gaussian' needs splat_mode='additive'")

    @staticmethod
    def preset(name: str) -> "STGSConfig":
        if name == "nuscenes":
            return STGSConfig()
        if name == "synthetic":
            # Gaussians up to 1.28 m (2x the paper's 0.64 m): 2,400 of them must cover a 100 x 100 ground layer
            return STGSConfig(pc_range=(-25.0, -25.0, -5.0, 25.0, 25.0, 3.0), image_size=(64, 112), num_gaussians=2400,
                              scale_range=(0.08, 1.28),
                              embed_dims=32, num_blocks=2, num_levels=3, num_frames=2, kernel_size=3, warmup_steps=20,
                              lr=2e-3, encoder="tiny", **_SMALL)
        if name == "demo":
            # the synthetic preset tuned to learn within the few minutes of `stgs demo` on a CPU: Gaussians cut
            # at 2 sigma (less splatting work per step), a higher learning rate with a short warm-up, the
            # Lovasz term weighted up (it optimises the IoU directly) and class weights balanced on the training
            # labels (the synthetic world's classes are far from nuScenes' frequencies)
            return dataclasses.replace(STGSConfig.preset("synthetic"), sigma=2.0, lr=8e-3, warmup_steps=10,
                                       lovasz_weight=5.0, class_weights="balanced")
        if name == "tiny":
            return STGSConfig(pc_range=(-16.0, -16.0, -5.0, 16.0, 16.0, 3.0), voxel_size=1.0, image_size=(32, 48),
                              num_gaussians=300, embed_dims=16, num_blocks=2, num_levels=2, num_frames=2,
                              kernel_size=3, warmup_steps=5, lr=1e-3, encoder="tiny", **_SMALL)
        raise ValueError(f"unknown preset {name!r}: choose nuscenes, synthetic, demo or tiny, or give a config "
                             f"file (.json, or .yaml with PyYAML)")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict, legacy: bool = False) -> "STGSConfig":
        """``legacy=True`` (checkpoints): keys the dict lacks because it was saved before they existed take
        the value that reproduces what that older code did (:data:`LEGACY`), not today's default."""
        known = {f.name for f in dataclasses.fields(STGSConfig)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"config: unknown keys {sorted(unknown)}")
        if legacy:
            d = {**{k: v for k, v in LEGACY.items() if k not in d}, **d}
        return STGSConfig(**d)

    def to_json(self, path: str) -> None:
        with open(path, "w") as fh:
            json.dump(self.to_dict(), fh, indent=1)

    @staticmethod
    def from_json(path: str) -> "STGSConfig":
        """The config of a JSON file of settings (``ValueError`` ``config: ...`` for a duplicate key, a top level
        that is no mapping, or a field out of range)."""
        def pairs(items):
            keys = [k for k, _ in items]
            twice = sorted({k for k in keys if keys.count(k) > 1})
            if twice:
                raise ValueError(f"config: {path}: {twice} given more than once")
            return dict(items)

        with open(path) as fh:
            try:
                data = json.load(fh, object_pairs_hook=pairs)
            except json.JSONDecodeError as e:
                raise ValueError(f"config: {path} is not valid JSON: {e}") from None
        return STGSConfig.from_dict(_settings(data, path))

    def to_yaml(self, path: str) -> None:
        import yaml  # optional dependency

        with open(path, "w") as fh:
            yaml.safe_dump(json.loads(json.dumps(self.to_dict())), fh, sort_keys=False)

    @staticmethod
    def from_yaml(path: str) -> "STGSConfig":
        import yaml

        class Loader(yaml.SafeLoader):
            """PyYAML's safe loader, refusing a key given twice (it would keep the last one silently)."""

            def construct_mapping(self, node, deep=False):
                keys = [self.construct_object(k, deep=deep) for k, _ in node.value]
                twice = sorted({str(k) for k in keys if keys.count(k) > 1})
                if twice:
                    raise ValueError(f"config: {path}: {twice} given more than once")
                return super().construct_mapping(node, deep=deep)

        with open(path) as fh:
            try:
                data = yaml.load(fh, Loader=Loader)  # noqa: S506 (a SafeLoader)
            except yaml.YAMLError as e:
                raise ValueError(f"config: {path} is not valid YAML: {e}") from None
        return STGSConfig.from_dict(_settings(data, path))
