"""The paper's ablations (Tables II-V) on the synthetic world: one config per row, trained on the same
scenes with the same seed and step budget, evaluated on held-out scenes; writes a Markdown table + JSON.

Rows (overrides of the base preset): ``baseline`` (GaussianFormer's 7 fixed + 2 learnable key points, no
GISA, tau = 1), ``gga``, ``vga``, ``gisa`` (both + GSFA), ``gatf_t2`` and
``gatf_t3`` (GISA + tight GATF, tau = 2 / 3), ``loose_t3``, ``coupled_t3``, ``history_t3`` (tight, gtff =
"history").
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Optional, Sequence

import torch

from .config import STGSConfig
from .data import SyntheticDataset
from .train import evaluate, train

ROWS = {
    "baseline": dict(use_gga=False, use_vga=False, num_frames=1, fusion="none"),
    "gga": dict(use_gga=True, use_vga=False, num_frames=1, fusion="none"),
    "vga": dict(use_gga=False, use_vga=True, num_frames=1, fusion="none"),
    "gisa": dict(num_frames=1, fusion="none"),
    "gatf_t2": dict(num_frames=2, fusion="tight"),
    "gatf_t3": dict(num_frames=3, fusion="tight"),
    "loose_t3": dict(num_frames=3, fusion="loose"),
    "coupled_t3": dict(num_frames=3, fusion="coupled"),
    "history_t3": dict(num_frames=3, fusion="tight", gtff="history"),
}


def run_ablation(out_dir: str, rows: Optional[Sequence[str]] = None, base: str = "synthetic", steps: int = 200,
                 train_scenes: int = 8, val_scenes: int = 2, frames: int = 6, device: str = "cpu",
                 seeds: Sequence[int] = (0,), progress: bool = True) -> list:
    """Train and evaluate every row once per seed (the seed sets the initial weights and the data order; the
    scenes stay the same); returns one result per (row, seed), written to ``ablation.json`` / ``.md``
    (rows run with several seeds get a mean +- spread line)."""
    rows = list(rows or ROWS)
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise ValueError(f"unknown ablation rows {unknown}; choose from {list(ROWS)}")
    os.makedirs(out_dir, exist_ok=True)
    results = []
    for name, seed in [(r, sd) for r in rows for sd in seeds]:
        cfg = dataclasses.replace(STGSConfig.preset(base), **ROWS[name])
        torch.manual_seed(seed)
        t0 = time.time()
        train_set = SyntheticDataset(cfg, "train", num_scenes=train_scenes, frames_per_scene=frames)
        val_set = SyntheticDataset(cfg, "val", num_scenes=val_scenes, frames_per_scene=frames)
        res = train(cfg, train_set, steps, os.path.join(out_dir, f"{name}_seed{seed}"), device=device,
                    resume=False, progress=progress, seed=seed)
        m = evaluate(res["model"], val_set, device)
        # the training scenes too: a gap between the two says how much a row memorised its training set
        fit = evaluate(res["model"], train_set, device)
        results.append({"row": name, "seed": seed, "overrides": ROWS[name], "steps": res["step"], "iou": m["iou"],
                        "miou": m["miou"], "mstcv": m["mstcv"], "minstcv": m["minstcv"], "maxstcv": m["maxstcv"],
                        "train_iou": fit["iou"], "train_miou": fit["miou"], "train_scenes": train_scenes,
                        "val_scenes": val_scenes, "frames": frames,
                        "final_loss": res["losses"][-1], "seconds": time.time() - t0})
        r = results[-1]
        print(f"{name} (seed {seed}): IoU {r['iou']:.4f} mIoU {r['miou']:.4f} mSTCV {r['mstcv']:.4f} "
              f"({r['seconds']:.0f} s)", flush=True)
        _write(out_dir, results, base, steps)  # after every row: a cut-short run keeps what it finished
    return results


def _write(out_dir: str, results: list, base: str, steps: int) -> None:
    for name, text in (("ablation.json", json.dumps(results, indent=1, default=lambda x: None)),
                       ("ablation.md", table(results, base, steps))):
        tmp = os.path.join(out_dir, name + ".tmp")
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, os.path.join(out_dir, name))


def table(results: list, base: str, steps: int) -> str:
    """The ablation's Markdown table of ``results`` (one dict per row, metrics as fractions, shown in percent)
    against the ``base`` row, trained ``steps`` steps."""
    def f(x):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f}"

    keys = ("iou", "miou", "mstcv", "minstcv", "maxstcv", "train_iou", "train_miou")
    r0 = results[0] if results else {}
    scenes = (f"{r0['train_scenes']} training / {r0['val_scenes']} held-out scenes of {r0['frames']} frames"
              if "train_scenes" in r0 else "same scenes")
    lines = [f"Base preset `{base}`, {steps} steps per row, {scenes}; percentages (STCV: lower is better; "
             "IoU, mIoU and STCV on the held-out scenes, train IoU / mIoU on the training scenes).",
             "", "| row | seed | overrides | IoU | mIoU | mSTCV | minSTCV | maxSTCV | train IoU | train mIoU |",
             "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    by_row: dict = {}
    for r in results:
        by_row.setdefault(r["row"], []).append(r)
    for row, rs in by_row.items():
        ov = ", ".join(f"{k}={v}" for k, v in rs[0]["overrides"].items())
        for r in rs:
            lines.append(f"| {row} | {r.get('seed', 0)} | {ov} | " + " | ".join(f(r.get(k)) for k in keys) + " |")
        if len(rs) > 1:  # mean and half the range over the seeds
            cells = []
            for k in keys:
                v = [r[k] for r in rs if r.get(k) is not None and r[k] == r[k]]
                cells.append("-" if not v else f"{100 * sum(v) / len(v):.2f} +- {50 * (max(v) - min(v)):.2f}")
            lines.append(f"| {row} | mean +- half range | | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
