"""The ST-GS model: image encoder, Gaussian queries, encoder blocks with GISA and GATF, splatting head.

``STGS(config).forward(batch)`` takes the batch format of ``stgs.data`` (``images [B, T, N, 3, H, W]``,
``lidar2img [B, T, N, 4, 4]``, ``lidar2global [B, T, 4, 4]``, frames oldest first, the current frame last)
and returns ``{"logits": [B, C, X, Y, Z], "logits_per_block": [...], "gaussians": {...}}``;
``loss(outputs, batch)`` sums the occupancy loss of every block's logits.

Temporal fusion (``config.fusion``): ``"tight"`` fuses the history frames inside every block's
cross-attention (GATF), ``"loose"`` once after the last block (one more attention, GTFF and refinement),
``"coupled"`` both, ``"none"`` ignores the history frames. With T = 1 no fusion happens.
"""

from __future__ import annotations

import warnings

import torch
from torch import nn

from stgs_kernels import GridSpec
from stgs_kernels.sampling import check_cameras

from ..config import STGSConfig
from ..losses import class_weight_tensor, occupancy_losses
from .attention import FlatFeatures, Frames
from .block import SplatHead, STGSBlock
from .encoder import ResNetFPN, TinyImageEncoder, load_encoder_checkpoint
from .gatf import GTFF, current_to_history
from .gaussians import GaussianQueries, decode


def build_encoder(config: STGSConfig):
    """``config.encoder``: ``tiny``, ``resnet18`` / ``resnet50`` / ``resnet101`` (+ ``-dcn``: DCNv2 in stages
    3-4, on ``stgs_kernels.deform_conv2d``) with an FPN of ``num_levels`` levels of ``embed_dims`` channels."""
    name = config.encoder
    if name == "tiny":
        return TinyImageEncoder(config.embed_dims, config.num_levels)
    depth, _, dcn = name.partition("-")
    if depth not in ("resnet18", "resnet50", "resnet101") or dcn not in ("", "dcn"):
        raise ValueError(f"unknown encoder {name!r}: tiny, resnet18, resnet50, resnet101, resnet101-dcn")
    return ResNetFPN(depth, config.embed_dims, config.num_levels, dcn=dcn == "dcn", style=config.backbone_style,
                     fpn_start_level=config.fpn_start_level, frozen_stages=config.backbone_frozen_stages,
                     norm_eval=config.backbone_norm_eval)


class STGS(nn.Module):
    """The ST-GS model of a :class:`~stgs.STGSConfig`: ``forward(batch)`` -> ``{"logits": [B, 18, X, Y, Z],
    "logits_per_block", "gaussians"}``, ``loss(outputs, batch)`` -> ``{"total": scalar, ...}``."""

    def __init__(self, config: STGSConfig):
        super().__init__()
        c = self.config = config
        self.encoder_report = None
        self.grid = GridSpec.from_pc_range(list(c.pc_range), c.voxel_size)
        S = c.num_classes - 1
        self.encoder = build_encoder(c)
        if c.pretrained:
            self.encoder_report = load_encoder_checkpoint(self.encoder, c.pretrained)
        elif c.encoder != "tiny" and (c.backbone_frozen_stages > 0 or c.backbone_norm_eval):
            warnings.warn(f"encoder {c.encoder!r} has frozen stages / batch norms (backbone_frozen_stages="
                          f"{c.backbone_frozen_stages}, backbone_norm_eval={c.backbone_norm_eval}) but no pretrained "
                          "checkpoint: those layers keep their random initial weights", stacklevel=2)
        self.queries = GaussianQueries(c.num_gaussians, c.embed_dims, S)
        self.blocks = nn.ModuleList([
            STGSBlock(c.embed_dims, S, c.num_groups, c.num_levels, c.num_points, c.pc_range, c.scale_range,
                      self_encoding=c.self_encoding and i > 0, grid_size=c.voxel_size, kernel_size=c.kernel_size,
                      use_gga=c.use_gga, use_vga=c.use_vga, order=c.block_order)
            for i in range(c.num_blocks)])
        temporal = c.num_frames > 1
        tight = temporal and c.fusion in ("tight", "coupled")
        self.gtff = nn.ModuleList([GTFF(c.embed_dims, c.num_frames, c.gtff) for _ in range(c.num_blocks)]) \
            if tight else None
        self.loose_gtff = GTFF(c.embed_dims, c.num_frames, c.gtff) \
            if temporal and c.fusion in ("loose", "coupled") else None
        self.head = SplatHead(self.grid, c.pc_range, c.scale_range, c.splat_mode, c.sigma, c.empty_logit, c.empty,
                              c.empty_mean, c.empty_scale)

    def _check(self, batch: dict) -> None:
        c = self.config
        images = batch["images"]
        if images.dim() != 6:
            raise ValueError(f"images must be [B, T, N, 3, H, W], got {tuple(images.shape)}")
        B, T, N = images.shape[:3]
        if N != c.num_cams:
            raise ValueError(f"the config expects {c.num_cams} cameras, the batch has {N}")
        if tuple(images.shape[-2:]) != tuple(c.image_size):
            raise ValueError(f"images are {tuple(images.shape[-2:])} but the config expects {tuple(c.image_size)}")
        if T != c.num_frames:
            raise ValueError(f"the config fuses {c.num_frames} frames, the batch has {T}")
        if tuple(batch["lidar2img"].shape[:3]) != (B, T, N):
            raise ValueError(f"lidar2img must be [B, T, N, 4, 4] = [{B}, {T}, {N}, 4, 4]")

    def encode(self, images: torch.Tensor) -> list:
        """``[B, T, N, 3, H, W]`` -> L levels of ``[B, T, N, D, h, w]``. Under autograd the history frames
        (all but the last) are encoded without gradient unless ``config.history_backbone_grad``: the
        backbone learns from the current frame, as BEVFormer builds its history BEV, and a training step
        keeps one frame's backbone activations instead of tau."""
        B, T, N = images.shape[:3]
        if T == 1 or not torch.is_grad_enabled() or self.config.history_backbone_grad:
            levels = self.encoder(images.flatten(0, 2))
            return [f.reshape(B, T, N, *f.shape[1:]) for f in levels]
        with torch.no_grad():
            past = self.encoder(images[:, :-1].flatten(0, 2))
        now = self.encoder(images[:, -1].flatten(0, 1))
        return [torch.cat([p.reshape(B, T - 1, N, *p.shape[1:]), c.reshape(B, 1, N, *c.shape[1:])], dim=1)
                for p, c in zip(past, now)]

    def forward(self, batch: dict, features: list = None, check: bool = True) -> dict:
        """The batch (``features``: its frames' levels, when encoded already) -> logits per block and Gaussians.
        The cameras and poses are checked first (``check_cameras``, ``check_rigid``: on a GPU each reads values
        back, so they come before any of the call's work is queued); ``check=False`` skips them for a caller that
        checked them before queueing work of its own (as :class:`~stgs.streaming.StreamingSTGS` does)."""
        self._check(batch)
        images, l2i = batch["images"], batch["lidar2img"]
        B, T = images.shape[:2]
        temporal = T > 1 and (self.gtff is not None or self.loose_gtff is not None)
        if check:
            check_cameras(l2i)  # once here; the attention ops then skip theirs
        transforms = current_to_history(batch["lidar2global"].double(), check=check).to(images.dtype) \
            if temporal else None
        feats = features if features is not None else self.encode(images)
        history = None
        if temporal:
            history = Frames.of(feats, l2i, transforms)  # every frame flattened once, read by every block
            current = history.current()
        else:
            current = FlatFeatures.of([f[:, -1] for f in feats])
        raw, emb = self.queries(B)
        per_block, points = [], None
        for i, block in enumerate(self.blocks):
            gtff = self.gtff[i] if self.gtff is not None else None
            emb, raw, points = block(emb, raw, current, l2i[:, -1], self.config.image_size,
                                     history=history if gtff is not None else None, gtff=gtff, check_cameras=False)
            per_block.append(self.head(raw))
        if self.loose_gtff is not None:
            last = self.blocks[-1]
            emb = last.attend(emb, points, current, l2i[:, -1], self.config.image_size, history, self.loose_gtff,
                              check_cameras=False)
            g = decode(raw, self.head.pc_bounds, self.config.scale_range)
            raw = last.refine(emb, raw, g.means)
            per_block.append(self.head(raw))
        g = decode(raw, self.head.pc_bounds, self.config.scale_range)
        return {"logits": per_block[-1], "logits_per_block": per_block,
                "gaussians": {"means": g.means, "scales": g.scales, "rotations": g.rotations,
                              "opacities": g.opacities, "semantics": g.semantics}}

    def _class_weights(self, weights, logits: torch.Tensor) -> torch.Tensor:
        """The loss's class weights on the logits' device, made once per config value and device (not copied from
        the host on every call: on CUDA that copy waits for the GPU)."""
        key = (None if weights is None else tuple(float(w) for w in weights), logits.shape[1], logits.device)
        memo = getattr(self, "_class_weight_memo", None)
        if memo is None or memo[0] != key:
            with torch.inference_mode(False):  # a plain tensor, which later training steps may save for backward
                memo = self._class_weight_memo = (key, class_weight_tensor(weights, logits.shape[1], logits.device))
        return memo[1]

    def loss(self, outputs: dict, batch: dict) -> dict:
        """Per-block occupancy losses and their sum, always in float32 (also after a bfloat16 autocast forward)."""
        labels = batch["labels"]
        weights = self.config.class_weights
        if weights == "balanced":
            raise ValueError("config: class_weights='balanced' is computed from the training labels by "
                             "stgs.train.train (or stgs.train.resolve_class_weights) before the model is built")
        weights = None if weights == "gaussianformer" else weights
        total, parts = 0.0, {}
        per_block = [logits.float() for logits in outputs["logits_per_block"]]
        losses = occupancy_losses(per_block, labels, class_weights=self._class_weights(weights, per_block[0]),
                                  ce_weight=self.config.ce_weight, lovasz_weight=self.config.lovasz_weight)
        for i, l_ in enumerate(losses):
            parts[f"block{i}"] = l_["total"].detach()
            total = total + l_["total"]
        return {"total": total, **parts}
