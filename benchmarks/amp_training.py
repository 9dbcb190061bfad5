"""The synthetic world trained twice from the same seed, scenes and step budget: float32, then the torch layers under
bfloat16 autocast (the kernels then reading and writing bfloat16 features), each evaluated on the same held-out
scenes. The issue's bar: the two IoUs within 0.01.

    python benchmarks/amp_training.py --steps 300 --json amp_training.json          # the CPU, ~25 min on 2 cores
    python benchmarks/amp_training.py --device cuda --steps 1000 --json amp.json
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from stgs import STGSConfig
from stgs.data import SyntheticDataset
from stgs.train import evaluate, train

from common import device_name, write_json


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="synthetic")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--train-scenes", type=int, default=8)
    p.add_argument("--val-scenes", type=int, default=2)
    p.add_argument("--frames", type=int, default=6, help="frames per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="where the two runs' checkpoints go (default: a temporary folder)")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if args.steps < 1:
        p.error("--steps must be at least 1")
    cfg = STGSConfig.preset(args.preset)
    train_set = SyntheticDataset(cfg, "train", num_scenes=args.train_scenes, frames_per_scene=args.frames)
    val_set = SyntheticDataset(cfg, "val", num_scenes=args.val_scenes, frames_per_scene=args.frames)
    results = {"device": device_name(torch.device(args.device)), "torch": torch.__version__,
               "date": time.strftime("%Y-%m-%d"), "preset": args.preset, "steps": args.steps,
               "train_scenes": args.train_scenes, "val_scenes": args.val_scenes, "frames": args.frames,
               "seed": args.seed, "rows": {}}
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or tmp
        for name, amp in (("float32", False), ("bfloat16 autocast", True)):
            t0 = time.time()
            res = train(cfg, train_set, args.steps, os.path.join(out, name.split()[0]), device=args.device,
                        resume=False, seed=args.seed, amp=amp)
            m = evaluate(res["model"], val_set, args.device)
            results["rows"][name] = {"iou": m["iou"], "miou": m["miou"], "final_loss": res["losses"][-1],
                                     "seconds": time.time() - t0}
            print(f"{name}: IoU {m['iou']:.4f}, mIoU {m['miou']:.4f}, final loss {res['losses'][-1]:.4f} "
                  f"({time.time() - t0:.0f} s)", flush=True)
            write_json(args.json, results)
    a, b = results["rows"]["float32"], results["rows"]["bfloat16 autocast"]
    results["iou_difference"] = b["iou"] - a["iou"]
    results["miou_difference"] = b["miou"] - a["miou"]
    print(f"bfloat16 - float32: IoU {results['iou_difference']:+.4f}, mIoU {results['miou_difference']:+.4f}")
    write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
