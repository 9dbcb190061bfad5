"""The occupancy loss alone (``stgs.losses.occupancy_loss``: class-weighted cross-entropy + Lovasz-softmax), on
logits laid out as the model's splat head gives them (``[1, 18, X, Y, Z]``, channels-last in memory).

    python benchmarks/loss.py [--preset synthetic] [--device cpu|cuda] [--repeats N] [--json FILE]

Two label grids of the preset's size: "random" (every voxel a uniform class in [0, 18), as
``benchmarks/model.py`` feeds the model: about 8/9 of the voxels enter the Lovasz term) and "scene" (frame 0
of the first synthetic training scene: a few percent of the voxels are labelled and not empty). Medians of
the forward (no grad) and forward+backward (the gradient of the logits).
"""

from __future__ import annotations

import argparse
import time

import torch

from stgs.config import STGSConfig
from stgs.losses import occupancy_loss
from stgs_kernels import GridSpec

from common import device_name, measure, print_table, repeats_of, run_arguments, write_json


def label_grids(cfg: STGSConfig, seed: int = 0) -> dict:
    """``{"random": [1, X, Y, Z], "scene": [1, X, Y, Z]}`` int64 labels of the preset's grid."""
    from stgs.data.synthetic import SyntheticWorld

    grid = GridSpec.from_pc_range(list(cfg.pc_range), cfg.voxel_size)
    gen = torch.Generator().manual_seed(seed)
    world = SyntheticWorld(seed=0, grid=grid, image_size=tuple(cfg.image_size), num_cams=cfg.num_cams)
    return {"random": torch.randint(0, 18, (1, *grid.shape), generator=gen),
            "scene": world.frame(0)["labels"].long()[None]}


def channels_last_logits(shape, device, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(leaf [1, X, Y, Z, 18], logits [1, 18, X, Y, Z])``: random logits stored channels-last (the splat
    head's layout) as a view of a leaf requiring grad."""
    gen = torch.Generator().manual_seed(seed)
    leaf = torch.randn(1, *shape, 18, generator=gen).to(device).requires_grad_()
    return leaf, leaf.movedim(-1, 1)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="synthetic")
    run_arguments(p, cpu_repeats=9)
    args = p.parse_args(argv)
    device = torch.device(args.device)
    repeats = repeats_of(args, device)
    cfg = STGSConfig.preset(args.preset)
    grids = label_grids(cfg)
    results = {"device": device_name(device), "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "preset": args.preset, "repeats": repeats, "rows": []}
    rows = []
    for name, labels in grids.items():
        if args.small:
            labels = labels[:, :8, :8]
        labels = labels.to(device)
        leaf, logits = channels_last_logits(labels.shape[1:], device)

        def fwd():
            with torch.no_grad():
                return occupancy_loss(logits, labels)["total"]

        def fwd_bwd():
            leaf.grad = None
            occupancy_loss(logits, labels)["total"].backward()

        row = measure(fwd, fwd_bwd, device, repeats, warmup=2)
        kept = int(((labels != 0) & (labels != 17)).sum())
        results["rows"].append({"labels": name, "lovasz_voxels": kept, **row})
        rows.append((f"{name} ({kept:,} in the Lovasz term)", row))
    print(f"occupancy loss ({args.preset} grid, 18 classes) on {results['device']}, median of {repeats}")
    print_table(rows, label="labels", width=36)
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
