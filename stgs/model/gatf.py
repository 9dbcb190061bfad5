"""GATF (paper eqs. 14-17): ego-motion alignment of reference points into history frames, and the gated
temporal feature fusion (GTFF) of the history embeddings into the current one.

Embeddings of a clip are ``[B, T, K, D]``, frames oldest first and the current frame last (the batch
format's order); poses are ``lidar2global [B, T, 4, 4]``.
"""

from __future__ import annotations

import torch
from torch import nn


def check_rigid(pose: torch.Tensor, name: str = "lidar2global", tol: float = 1e-4) -> None:
    """Raise ``ValueError`` unless every ``[..., 4, 4]`` matrix is a rigid transform (rotation + translation)."""
    if pose.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape [..., 4, 4], got {tuple(pose.shape)}")
    # a few 4x4 matrices: checked on the CPU after one copy (one wait for the GPU instead of three)
    p = pose.detach().to("cpu", torch.float64)
    if not torch.isfinite(p).all():
        raise ValueError(f"{name} holds non-finite values")
    R = p[..., :3, :3]
    eye = torch.eye(3, dtype=p.dtype, device=p.device)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=p.dtype, device=p.device)
    ok = ((R @ R.transpose(-1, -2) - eye).abs().amax(dim=(-1, -2)) < tol) & (torch.linalg.det(R) > 0)
    ok &= (p[..., 3, :] - bottom).abs().amax(-1) < tol
    if not bool(ok.all()):
        raise ValueError(f"{name} must be rigid transforms (orthonormal rotation, det +1, last row 0 0 0 1)")


def current_to_history(lidar2global: torch.Tensor, check: bool = True) -> torch.Tensor:
    """``[B, T, 4, 4]`` poses -> ``[B, T, 4, 4]`` transforms T^{tau -> t} from the current (last) frame's LiDAR
    frame into each frame t's (identity for the current frame). The poses are checked by :func:`check_rigid`
    unless ``check=False`` (a caller that checked them already: on a GPU the check waits for it)."""
    if check:
        check_rigid(lidar2global)
    current = lidar2global[:, -1:]
    # solve_ex: rigid transforms are never singular, and solve's error check would read a value back (on a GPU a
    # wait for every queued kernel, the backbone's included)
    return torch.linalg.solve_ex(lidar2global, current.expand_as(lidar2global)).result


def align_points(points: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """points ``[B, ..., 3]`` by transforms ``[B, 4, 4]`` (eq. 14)."""
    shape = points.shape
    flat = points.reshape(shape[0], -1, 3)
    out = flat @ transform[:, :3, :3].transpose(-1, -2).to(points.dtype) + transform[:, None, :3, 3].to(points.dtype)
    return out.reshape(shape)


class GTFF(nn.Module):
    """Gated temporal feature fusion.

    ``lambda_T = sigmoid(MLP([Q^1, ..., Q^T]))`` (eq. 15) from the concatenated frames, then
    ``gtff="paper"``: ``Q~ = Q^T + lambda_T * Q^T`` (eq. 16 as printed: history enters through the gate only);
    ``gtff="history"``: ``Q~ = Q^T + lambda_T * mean(Q^1 .. Q^{T-1})`` (history gated into the current frame);
    then ``Q = LN(Q^T + MLP(Q~))`` (eq. 17). With T = 1 the history mean is zero.
    """

    def __init__(self, embed_dims: int = 128, num_frames: int = 3, gtff: str = "paper", hidden: int = None):
        super().__init__()
        if gtff not in ("paper", "history"):
            raise ValueError(f"gtff must be 'paper' or 'history', got {gtff!r}")
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        hidden = hidden or embed_dims
        self.num_frames, self.mode = num_frames, gtff
        self.weight_mlp = nn.Sequential(nn.Linear(num_frames * embed_dims, hidden), nn.ReLU(inplace=True),
                                        nn.Linear(hidden, embed_dims))
        self.refine = nn.Sequential(nn.Linear(embed_dims, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, embed_dims))
        self.norm = nn.LayerNorm(embed_dims)

    def forward(self, embeddings: torch.Tensor) -> torch.Tensor:
        """``[B, T, K, D]`` (current frame last) -> fused current embedding ``[B, K, D]``."""
        if embeddings.dim() != 4 or embeddings.shape[1] != self.num_frames:
            raise ValueError(f"embeddings must have shape [B, {self.num_frames}, K, D], got {tuple(embeddings.shape)}")
        B, T, K, D = embeddings.shape
        current = embeddings[:, -1]
        lam = torch.sigmoid(self.weight_mlp(embeddings.permute(0, 2, 1, 3).reshape(B, K, T * D)))
        if self.mode == "paper":
            gated = current + lam * current
        else:
            history = embeddings[:, :-1].mean(1) if T > 1 else torch.zeros_like(current)
            gated = current + lam * history
        return self.norm(current + self.refine(gated))
