"""The paper's ablations (Tables II-V) on the synthetic world: one config per row, trained on the same
scenes with the same seed and step budget, evaluated on held-out scenes; writes a Markdown table + JSON.

Rows (overrides of the base preset): ``baseline`` (learned key-point offsets only, tau = 1: our stand-in for
GaussianFormer's fixed + learnable key points), ``gga``, ``vga``, ``gisa`` (both + GSFA), ``gatf_t2`` and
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
                 train_scenes: int = 2, val_scenes: int = 1, frames: int = 6, device: str = "cpu", seed: int = 0,
                 progress: bool = True) -> list:
    rows = list(rows or ROWS)
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise ValueError(f"unknown ablation rows {unknown}; choose from {list(ROWS)}")
    os.makedirs(out_dir, exist_ok=True)
    results = []
    for name in rows:
        cfg = dataclasses.replace(STGSConfig.preset(base), **ROWS[name])
        torch.manual_seed(seed)
        t0 = time.time()
        train_set = SyntheticDataset(cfg, "train", num_scenes=train_scenes, frames_per_scene=frames)
        val_set = SyntheticDataset(cfg, "val", num_scenes=val_scenes, frames_per_scene=frames)
        res = train(cfg, train_set, steps, os.path.join(out_dir, name), device=device, resume=False,
                    progress=progress, seed=seed)
        m = evaluate(res["model"], val_set, device)
        results.append({"row": name, "overrides": ROWS[name], "steps": res["step"], "iou": m["iou"],
                        "miou": m["miou"], "mstcv": m["mstcv"], "minstcv": m["minstcv"], "maxstcv": m["maxstcv"],
                        "final_loss": res["losses"][-1], "seconds": time.time() - t0})
        if progress:
            r = results[-1]
            print(f"{name}: IoU {r['iou']:.4f} mIoU {r['miou']:.4f} mSTCV {r['mstcv']:.4f} ({r['seconds']:.0f} s)")
    with open(os.path.join(out_dir, "ablation.json"), "w") as fh:
        json.dump(results, fh, indent=1, default=lambda x: None)
    with open(os.path.join(out_dir, "ablation.md"), "w") as fh:
        fh.write(table(results, base, steps))
    return results


def table(results: list, base: str, steps: int) -> str:
    def f(x):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f}"

    lines = [f"Base preset `{base}`, {steps} steps per row, same data and seed; percentages (STCV: lower is better).",
             "", "| row | overrides | IoU | mIoU | mSTCV | minSTCV | maxSTCV |", "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        ov = ", ".join(f"{k}={v}" for k, v in r["overrides"].items())
        lines.append(f"| {r['row']} | {ov} | {f(r['iou'])} | {f(r['miou'])} | {f(r['mstcv'])} | {f(r['minstcv'])} | "
                     f"{f(r['maxstcv'])} |")
    return "\n".join(lines) + "\n"
