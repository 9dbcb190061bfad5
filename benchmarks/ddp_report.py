"""Report of benchmarks/ddp_scaling.sh: loss curves and samples/s of one GPU against several.

    python benchmarks/ddp_report.py OUT GPUS
"""

import json
import os
import statistics
import sys


def read(path):
    with open(os.path.join(path, "train_log.jsonl")) as fh:
        return [json.loads(line) for line in fh]


def samples_per_s(log, global_batch):
    """Median over steps after the first few (compilation, cache warm-up) of global batch / step time."""
    dt = [b["seconds"] - a["seconds"] for a, b in zip(log, log[1:])][5:]
    return global_batch / statistics.median(dt) if dt else float("nan")


def main():
    out, gpus = sys.argv[1], int(sys.argv[2])
    one, many, resumed = (read(os.path.join(out, name)) for name in ("one", "many", "resumed"))
    diff = max(abs(a["loss"] - b["loss"]) for a, b in zip(one, many))
    rel = max(abs(a["loss"] - b["loss"]) / abs(a["loss"]) for a, b in zip(one, many))
    res = [r for r in resumed]  # the first half from one GPU, the rest from the resumed multi-GPU run
    rdiff = max(abs(a["loss"] - b["loss"]) for a, b in zip(one, res))
    print(f"steps: one GPU {len(one)}, {gpus} GPUs {len(many)}, resumed {len(res)} (first {len(res) // 2} on one GPU)")
    print(f"loss curves, one GPU vs {gpus} GPUs, same global batch: max |diff| {diff:.4g} (max relative {rel:.3g}); "
          f"first {one[0]['loss']:.4f} vs {many[0]['loss']:.4f}, last {one[-1]['loss']:.4f} vs {many[-1]['loss']:.4f}")
    print(f"resumed on {gpus} GPUs from a one-GPU checkpoint: max |diff| to the straight run {rdiff:.4g}")
    s1, sn = samples_per_s(one, gpus), samples_per_s(many, gpus)
    print(f"samples/s (median step): one GPU {s1:.2f}, {gpus} GPUs {sn:.2f} -> scaling {sn / s1:.2f}x")
    json.dump({"gpus": gpus, "max_abs_loss_diff": diff, "max_rel_loss_diff": rel, "resume_max_abs_diff": rdiff,
               "samples_per_s_one": s1, "samples_per_s_many": sn},
              open(os.path.join(out, "report.json"), "w"), indent=1)


if __name__ == "__main__":
    main()
