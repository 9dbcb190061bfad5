"""Streaming inference and checkpoints.

``StreamingSTGS(model).step(frame)`` runs the model on a stream of single frames (the batch format with
T = 1): it caches the last ``tau - 1`` frames' image features, cameras and poses, so a frame's image encoder
runs once, and resets when the scene token changes. At the start of a scene, before ``tau - 1`` frames
have been seen, the oldest available frame stands in for the missing ones.

``save_checkpoint`` writes config, weights, optional optimizer state and extra state atomically;
``load_checkpoint`` rebuilds the model and restores them exactly.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from typing import Optional

import torch

from stgs_kernels.sampling import check_cameras

from . import __version__
from .config import STGSConfig
from .model import STGS
from .model.gatf import check_rigid


class StreamingSTGS:
    """Frame-by-frame inference with a model: ``step(frame)`` (a batch with T = 1) returns the current frame's
    logits, each frame's image features computed once and kept for the next ``tau - 1`` frames."""

    def __init__(self, model: STGS):
        self.model = model
        self.reset()

    def reset(self) -> None:
        self._scene = None
        self._cache: list = []  # (features per level [B, 1, N, D, h, w], lidar2img [B, 1, N, 4, 4], pose [B, 1, 4, 4])

    @torch.no_grad()
    def step(self, frame: dict) -> torch.Tensor:
        """frame: ``images [B, 1, N, 3, H, W]``, ``lidar2img [B, 1, N, 4, 4]``, ``lidar2global [B, 1, 4, 4]``,
        ``scene`` (list of B strings, one scene for the whole batch) -> logits ``[B, C, X, Y, Z]``."""
        if frame["images"].shape[1] != 1:
            raise ValueError(f"step() takes one frame (T = 1), got T = {frame['images'].shape[1]}")
        scene = tuple(frame.get("scene", [None]))
        if scene != self._scene:
            self.reset()
            self._scene = scene
        # the new frame's cameras and pose checked before its encoder is queued (on a GPU each check reads values
        # back, which would wait for that work); the cached frames were checked when they came
        check_cameras(frame["lidar2img"])
        check_rigid(frame["lidar2global"])
        feats = self.model.encode(frame["images"])
        self._cache.append((feats, frame["lidar2img"], frame["lidar2global"]))
        tau = self.model.config.num_frames
        self._cache = self._cache[-tau:]
        window = [self._cache[0]] * (tau - len(self._cache)) + self._cache
        levels = [torch.cat([w[0][i] for w in window], dim=1) for i in range(len(feats))]
        batch = {"images": frame["images"].expand(-1, tau, -1, -1, -1, -1),
                 "lidar2img": torch.cat([w[1] for w in window], dim=1),
                 "lidar2global": torch.cat([w[2] for w in window], dim=1)}
        return self.model(batch, features=levels, check=False)["logits"]


def save_checkpoint(path: str, model: STGS, optimizer: Optional[torch.optim.Optimizer] = None, **state) -> None:
    """Write ``{version, config, model, optimizer, state}`` to ``path`` atomically (temporary file + rename)."""
    payload = {"version": __version__, "config": model.config.to_dict(), "model": model.state_dict(),
               "optimizer": optimizer.state_dict() if optimizer is not None else None, "state": state}
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=_temporary_prefix(path), suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except (OSError, RuntimeError) as e:  # torch's writer reports a full disk as a RuntimeError of its own
        free = shutil.disk_usage(folder).free
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise OSError(f"cannot write checkpoint {path}: {reason} ({free / 2 ** 20:.1f} MiB free on its disk; the "
                      f"previous checkpoint, if any, is as it was)") from e
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _temporary_prefix(path: str) -> str:
    return "." + os.path.basename(path) + "."


def remove_stale_temporaries(path: str) -> list:
    """Remove the temporary files that saves of ``path`` left behind when killed mid-write (a save that ran
    to its end leaves none); returns their names."""
    folder = os.path.dirname(os.path.abspath(path))
    prefix = _temporary_prefix(path)
    stale = [n for n in (os.listdir(folder) if os.path.isdir(folder) else [])
             if n.startswith(prefix) and n.endswith(".tmp")]
    for name in stale:
        try:
            os.remove(os.path.join(folder, name))
        except FileNotFoundError:
            pass
    return stale


# the lines of torch's weights-only refusal that explain torch.load rather than the file
_BOILERPLATE = ("Weights only load failed", "Please file an issue", "Check the documentation")


def _load_failure(e: Exception) -> str:
    """One line saying why ``torch.load(weights_only=True)`` could not read a file."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    if lines and lines[0].startswith(_BOILERPLATE[0]):
        detail = [ln for ln in lines if not ln.startswith(_BOILERPLATE)]
        detail = " ".join(detail).replace("WeightsUnpickler error: ", "")
        if "GLOBAL" in detail:
            return f"it holds Python objects besides tensors and plain values, not loaded ({detail})"
        return f"not a checkpoint ({detail or 'unreadable pickle'})"
    return lines[0] if lines else type(e).__name__


def load_checkpoint(path: str, config: Optional[STGSConfig] = None, optimizer: Optional[torch.optim.Optimizer] = None,
                    map_location="cpu"):
    """-> ``(model, state)``. With ``config``, a checkpoint of a different config raises ``ValueError``.

    The file is read with ``torch.load(weights_only=True)``: a checkpoint holds tensors, numbers, strings and
    containers of them only, so a file that would run code when unpickled is refused, not run. Any file that
    cannot be read so (missing, truncated, not a checkpoint) raises ``ValueError`` naming it; a directory raises
    one that names the checkpoints inside it (``stgs train`` writes ``DIR/last.pt``, ``stgs demo``
    ``DIR/checkpoints/last.pt``)."""
    if os.path.isdir(path):
        found = sorted(f for f in os.listdir(path) if f.endswith(".pt"))
        run = os.path.join(path, "checkpoints", "last.pt")  # a demo's --out
        guess = None
        if found:
            guess = os.path.join(path, "last.pt" if "last.pt" in found else found[-1])
        elif os.path.isfile(run):
            guess = run
        hint = (f"; did you mean {guess}?" if guess else
                "; stgs train writes its checkpoint as OUT/last.pt, stgs demo as OUT/checkpoints/last.pt")
        raise ValueError(f"cannot read checkpoint {path}: it is a directory{hint}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # whatever the unpickler makes of a foreign file (it raises many kinds)
        raise ValueError(f"cannot read checkpoint {path}: {_load_failure(e)}") from e
    if not isinstance(payload, dict) or "config" not in payload or "model" not in payload:
        raise ValueError(f"{path} is not an ST-GS checkpoint")

    def bad(field: str, why: str):
        return ValueError(f"checkpoint {path}: its {field} {why}")

    if not isinstance(payload["config"], dict):
        raise bad("config", f"is a {type(payload['config']).__name__}, not a mapping of settings")
    try:
        saved = STGSConfig.from_dict(payload["config"], legacy=True)
    except (ValueError, TypeError) as e:
        raise bad("config", f"does not hold: {e}") from None
    if config is not None and config != saved:
        diff = sorted(k for k, v in config.to_dict().items() if saved.to_dict().get(k) != v)
        raise ValueError(f"checkpoint {path} was saved with another config (differs in {diff})")
    state = payload.get("state") or {}
    if not isinstance(state, dict):
        raise bad("state", f"is a {type(state).__name__}, not a mapping")
    step = state.get("step", 0)
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise bad("step", f"is {step!r}, not a whole number >= 0")
    losses = state.get("losses", [])
    if not isinstance(losses, (list, tuple)) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                        for v in losses):
        raise bad("losses", f"are {type(losses).__name__}, not a list of numbers")
    if not isinstance(payload["model"], dict):
        raise bad("model", f"is a {type(payload['model']).__name__}, not a state dict")
    model = STGS(saved)
    # load_state_dict lists every missing, unexpected and misshaped tensor over several lines: one line instead
    result = model.load_state_dict(payload["model"], strict=False) if _fits(model, payload["model"]) else None
    if result is None or result.missing_keys or result.unexpected_keys:
        raise bad("model", _mismatch(model, payload["model"]))
    if optimizer is not None and payload.get("optimizer") is not None:
        try:
            optimizer.load_state_dict(payload["optimizer"])
        except (ValueError, TypeError, KeyError, RuntimeError) as e:
            raise bad("optimizer state", f"does not fit the model's parameters ({str(e).splitlines()[0]})") from None
    return model, dict(state)


def _fits(model: torch.nn.Module, tensors: dict) -> bool:
    """Whether every tensor of ``tensors`` the model has is a tensor of the model's shape."""
    own = model.state_dict()
    return all(isinstance(v, torch.Tensor) and tuple(v.shape) == tuple(own[k].shape)
               for k, v in tensors.items() if k in own)


def _mismatch(model: torch.nn.Module, tensors: dict) -> str:
    """One line saying how ``tensors`` differ from the model's state dict (the first few of each kind)."""
    own = model.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    shaped = sorted(k for k in set(own) & set(tensors)
                    if not isinstance(tensors[k], torch.Tensor) or tuple(tensors[k].shape) != tuple(own[k].shape))
    parts = []
    for what, keys in (("missing", missing), ("unexpected", unexpected), ("of another shape", shaped)):
        if keys:
            parts.append(f"{len(keys)} {what} ({', '.join(keys[:3])}{', ...' if len(keys) > 3 else ''})")
    return "does not fit the config's model: tensors " + "; ".join(parts)
