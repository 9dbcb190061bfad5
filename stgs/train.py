"""Training and evaluation loops: AdamW, linear warm-up then cosine decay, gradient clipping, atomic
checkpoints every N steps and on interrupt, exact resume; DistributedDataParallel when a process group is
initialised (``torchrun``; gloo on CPU, NCCL on GPUs), with rank 0 writing the checkpoints."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from typing import Optional

import torch

from stgs_kernels import GridSpec

from .classes import IGNORE
from .config import STGSConfig
from .data.synthetic import collate
from .losses import balanced_class_weights
from .metrics import OccupancyMetrics, TemporalConsistency
from .model import STGS
from .runlock import run_lock
from .streaming import load_checkpoint, remove_stale_temporaries, save_checkpoint


class NonFiniteLoss(RuntimeError):
    """Training stopped at a step whose loss or gradient is not finite (its update not applied, nothing saved)."""


def learning_rate(step: int, total: int, config: STGSConfig) -> float:
    """The paper's schedule: linear warm-up over ``warmup_steps`` to ``lr``, then cosine decay to 0 at ``total``."""
    warm = max(1, min(config.warmup_steps, total // 2))
    if step < warm:
        return config.lr * (step + 1) / warm
    progress = (step - warm) / max(1, total - warm)
    return config.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def parameter_groups(model: STGS, config: STGSConfig) -> list:
    """AdamW groups: the image backbone at ``lr * backbone_lr_mult`` (GaussianFormer fine-tunes its FCOS3D
    backbone at 0.1x), everything else at ``lr``; each group carries its ``lr_mult``."""
    backbone = [p for n, p in model.named_parameters() if n.startswith("encoder.backbone.")]
    ids = {id(p) for p in backbone}
    rest = [p for p in model.parameters() if id(p) not in ids]
    groups = [{"params": rest, "lr_mult": 1.0}]
    if backbone:
        groups.append({"params": backbone, "lr_mult": float(config.backbone_lr_mult)})
    return groups


def _open_log(path: str, step: int):
    """The per-step log, continued at ``step``: a fresh run (step 0) starts it empty; a resumed run keeps
    the lines up to its checkpoint's step and drops those written after it (before an interrupt), and a
    line torn by a kill in the middle of its write."""
    kept = []
    if step > 0 and os.path.exists(path):
        # a line that is not UTF-8 (a write cut or garbled) is dropped as a torn one is
        with open(path, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if "\ufffd" in line:
                    continue
                if isinstance(record, dict) and isinstance(record.get("step"), int) and record["step"] <= step:
                    kept.append(line if line.endswith("\n") else line + "\n")
    fh = open(path, "w")
    fh.writelines(kept)
    return fh


def _to(batch: dict, device) -> dict:
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


PROGRESS_SECONDS = 30.0  # off a terminal, a progress line this often


def progress_bar(total: int, desc: str, enabled: bool = True, initial: int = 0, unit: str = "step",
                 interval: float = PROGRESS_SECONDS):
    """Progress on stderr when ``enabled``: a tqdm bar (count, rate, time left) on a terminal; elsewhere (a log
    file, CI) one line every ``interval`` seconds and one at the end (:class:`LogProgress`)."""
    if enabled and not sys.stderr.isatty():
        return LogProgress(total, desc, initial, unit, interval)
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True, leave=True,
                disable=not enabled)


class LogProgress:
    """The part of tqdm's interface the loops use (``update``, ``set_postfix``, ``close``, a context), writing
    ``desc: 40/180 steps, loss=0.8123, 3m12s, about 11m left`` lines to stderr every ``interval`` seconds."""

    def __init__(self, total: int, desc: str, initial: int, unit: str, interval: float):
        self.total, self.desc, self.n, self.unit, self.interval = total, desc, initial, unit, interval
        self.first, self.shown, self.postfix = initial, initial, ""
        self.start = self.last = time.time()

    def update(self, n: int = 1) -> None:
        self.n += n
        if time.time() - self.last >= self.interval:
            self._line()

    def set_postfix(self, refresh: bool = True, **values) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        if self.n != self.shown:  # the end, unless the last line showed it
            self._line()

    def _line(self) -> None:
        self.last, self.shown = time.time(), self.n
        spent = self.last - self.start
        done = self.n - self.first
        left = spent / done * (self.total - self.n) if done > 0 and self.total > self.n else 0.0
        parts = [f"{self.desc}: {self.n}/{self.total} {self.unit}s", self.postfix, _duration(spent)]
        if left > 0:
            parts.append(f"about {_duration(left)} left")
        print(", ".join(p for p in parts if p), file=sys.stderr, flush=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _duration(seconds: float) -> str:
    m, s = divmod(int(round(seconds)), 60)
    return f"{m}m{s:02d}s" if m else f"{s}s"


def label_counts(dataset, num_classes: int, progress: bool = False) -> torch.Tensor:
    """``[num_classes]`` voxel counts of each class over the ``labels`` of every item of ``dataset`` (labels
    outside ``[0, num_classes)`` are not counted)."""
    counts = torch.zeros(num_classes, dtype=torch.float64)
    with progress_bar(len(dataset), "counting labels", progress, unit="item") as bar:
        for i in range(len(dataset)):
            lab = torch.as_tensor(dataset[i]["labels"]).reshape(-1).long()
            counts += torch.bincount(lab[(lab >= 0) & (lab < num_classes)], minlength=num_classes).double()
            bar.update(1)
    return counts


def resolve_class_weights(config: STGSConfig, dataset, progress: bool = False) -> STGSConfig:
    """``config`` with ``class_weights="balanced"`` replaced by the weights of ``dataset``'s labels
    (:func:`stgs.losses.balanced_class_weights`; voxels labelled 0, which count nowhere, left out); any
    other config as it is."""
    if config.class_weights != "balanced":
        return config
    counts = label_counts(dataset, config.num_classes, progress)
    counts[IGNORE] = 0
    return dataclasses.replace(config, class_weights=balanced_class_weights(counts))


def train(config: STGSConfig, dataset, steps: int, out_dir: str, device: str = "cpu", batch_size: int = 1,
          ckpt_every: int = 50, resume: bool = True, progress: bool = True, seed: int = 0,
          max_seconds: Optional[float] = None, stop_after: Optional[int] = None,
          amp: Optional[bool] = None) -> dict:
    """Train ``STGS(config)`` for ``steps`` steps on ``dataset``; returns ``{"model", "losses", "step"}`` (see
    :func:`_train`). The run holds ``out_dir``'s lock while it runs (rank 0 of a DDP run): a second run into the
    same folder raises :class:`~stgs.runlock.OutputInUse` naming the first one's pid and host."""
    import torch.distributed as dist

    os.makedirs(out_dir, exist_ok=True)
    distributed = dist.is_available() and dist.is_initialized()
    if distributed and dist.get_rank() != 0:
        return _train(config, dataset, steps, out_dir, device, batch_size, ckpt_every, resume, progress, seed,
                      max_seconds, stop_after, amp)
    with run_lock(out_dir):
        return _train(config, dataset, steps, out_dir, device, batch_size, ckpt_every, resume, progress, seed,
                      max_seconds, stop_after, amp)


def _train(config: STGSConfig, dataset, steps: int, out_dir: str, device: str, batch_size: int, ckpt_every: int,
           resume: bool, progress: bool, seed: int, max_seconds: Optional[float], stop_after: Optional[int],
           amp: Optional[bool]) -> dict:
    """Train ``STGS(config)`` for ``steps`` steps on ``dataset``; returns ``{"model", "losses", "step"}``.

    ``seed`` seeds torch's global generator before the model is built (its initial weights) and fixes the
    data order, which depends only on it and the step, so the same call gives the same run and resuming from
    ``out_dir/last.pt`` continues exactly. ``max_seconds`` stops early (with a checkpoint and a warning) once
    the wall time is spent; ``stop_after`` stops (with a checkpoint) after that many steps of this call,
    keeping the schedule of ``steps``.
    ``amp`` (default: on for CUDA) runs the torch layers under bfloat16 autocast; the Warp kernels always
    compute in float32 (the sampling reads bfloat16 image features as they are stored). A one-process run computes
    each backward on the calling thread (``torch.autograd.set_multithreading_enabled(False)``: the same gradients,
    without autograd's hand-over to its CUDA device thread); a DDP run keeps the caller's setting."""
    import torch.distributed as dist

    distributed = dist.is_available() and dist.is_initialized()
    rank, world = (dist.get_rank(), dist.get_world_size()) if distributed else (0, 1)
    os.makedirs(out_dir, exist_ok=True)
    ckpt = os.path.join(out_dir, "last.pt")
    if rank == 0:  # under the run's lock: no other run is saving here
        remove_stale_temporaries(ckpt)
    config = resolve_class_weights(config, dataset, progress and rank == 0)
    torch.manual_seed(seed)  # the initial weights depend on the seed alone (a resume loads them instead)
    model = STGS(config).to(device)
    opt = torch.optim.AdamW(parameter_groups(model, config), lr=config.lr, weight_decay=config.weight_decay)
    if model.encoder_report is not None and rank == 0:
        r = model.encoder_report
        print(f"backbone checkpoint {config.pretrained}: {r['loaded']} tensors loaded, {len(r['missing'])} missing, "
              f"{len(r['unexpected'])} unexpected, {len(r['mismatched'])} of another shape", file=sys.stderr)
    if distributed:
        # every rank starts from rank 0's weights
        for p in model.parameters():
            dist.broadcast(p.data, 0)
    step, losses = 0, []
    if resume and os.path.exists(ckpt):
        loaded, state = load_checkpoint(ckpt, config=config, optimizer=opt, map_location=device)
        model.load_state_dict(loaded.state_dict())
        step, losses = state.get("step", 0), list(state.get("losses", []))
    n = len(dataset)
    first_step = step
    start = time.time()
    log = _open_log(os.path.join(out_dir, "train_log.jsonl"), step) if rank == 0 else None
    net = torch.nn.parallel.DistributedDataParallel(model) if distributed else model
    use_amp = (torch.device(device).type == "cuda") if amp is None else bool(amp)
    progress = progress and rank == 0

    saved = [step] if step > 0 else []  # the step the checkpoint holds (a resumed run's until it saves)

    def checkpoint():
        if rank == 0:
            save_checkpoint(ckpt, model, opt, step=step, losses=losses)
        saved[:] = [step]
        if distributed:
            dist.barrier()

    model.train()
    bar = progress_bar(steps, "training", progress, initial=step)
    try:
        while step < steps:
            # the global batch of this step is batch_size * world items of one seeded order; rank r takes
            # its slice, so the data seen does not depend on how many processes share it
            global_batch = batch_size * world
            epoch, pos = divmod(step * global_batch, n)
            order = torch.randperm(n, generator=torch.Generator().manual_seed(seed + epoch))
            idx = [int(order[(pos + rank * batch_size + j) % n]) for j in range(batch_size)]
            batch = _to(collate([dataset[i] for i in idx]), device)
            lr = learning_rate(step, steps, config)
            for group in opt.param_groups:
                group["lr"] = lr * group["lr_mult"]
            with torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=use_amp):
                outputs = net(batch)
            loss = model.loss(outputs, batch)["total"]
            opt.zero_grad(set_to_none=True)
            # on CUDA, autograd runs a backward on its device thread while this one waits, so each thread runs its
            # share of the ops' host code right after waiting, when a host thread runs slower: one process runs
            # the backward on this thread (thread-local; a CPU backward runs here anyway); DDP keeps the caller's
            # setting
            with torch.autograd.set_multithreading_enabled(distributed and torch.autograd.is_multithreading_enabled()):
                loss.backward()  # DDP averages the gradients over the ranks
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            value = loss.detach()
            if distributed:
                dist.all_reduce(value)
                value /= world
            loss_value, norm_value = value.item(), float(grad_norm)
            if not (math.isfinite(loss_value) and math.isfinite(norm_value)):
                # the update is not applied and nothing is saved: the checkpoint keeps the last good step
                what = f"the loss is {loss_value}" if not math.isfinite(loss_value) else \
                    f"the gradient's norm is {norm_value}"
                held = f"{ckpt} keeps step {saved[0]}" if saved else "no checkpoint was written"
                raise NonFiniteLoss(f"training stopped at step {step + 1}: {what} (the weights, the data or the "
                                    f"learning rate have gone wrong); {held}")
            opt.step()
            step += 1
            losses.append(loss_value)
            if log is not None:  # one JSON line per step: step, loss, learning rate, seconds since start
                try:
                    log.write(json.dumps({"step": step, "loss": losses[-1], "lr": lr,
                                          "seconds": round(time.time() - start, 3)}, allow_nan=False) + "\n")
                    log.flush()
                except OSError as e:  # a full disk: say which file (the OS's message names none)
                    raise OSError(f"cannot write {log.name}: {e.strerror or e}") from e
            bar.update(1)
            bar.set_postfix(loss=f"{losses[-1]:.4f}", refresh=False)
            if step % ckpt_every == 0 or step == steps:
                checkpoint()
            if stop_after is not None and step - first_step >= stop_after:
                checkpoint()
                break
            if max_seconds is not None and time.time() - start > max_seconds:
                checkpoint()
                bar.close()
                if rank == 0:
                    print(f"warning: stopped after {step} of {steps} steps: the time limit of {max_seconds:.0f} s "
                          f"was reached (the checkpoint {ckpt} holds step {step})", file=sys.stderr)
                break
    except KeyboardInterrupt:
        if rank == 0:
            save_checkpoint(ckpt, model, opt, step=step, losses=losses)
        bar.close()
        sys.stderr.write(f"\ninterrupted: checkpoint of step {step} written to {ckpt}\n")
        raise
    finally:
        bar.close()
        if log is not None:
            log.close()
    return {"model": model, "losses": losses, "step": step}


@torch.no_grad()
def evaluate(model: STGS, dataset, device: str = "cpu", progress: bool = False) -> dict:
    """IoU / mIoU over the dataset and STCV over each scene's frames in order."""
    model.eval()
    occ = OccupancyMetrics()
    grid = GridSpec.from_pc_range(list(model.config.pc_range), model.config.voxel_size)
    tc = TemporalConsistency(grid)
    predictions = []
    with progress_bar(len(dataset), "evaluating", progress, unit="clip") as bar:
        for i in range(len(dataset)):
            item = dataset[i]
            batch = _to(collate([item]), device)
            pred = model(batch)["logits"].argmax(1).cpu()
            occ.update(pred, item["labels"][None])
            tc.update(pred[0], item["lidar2global"][-1], item["scene"])
            predictions.append(pred[0])
            bar.update(1)
    return {**occ.compute(), **{k: v for k, v in tc.compute().items()}, "predictions": predictions}
