"""The paper's ablation tables (II-V) from an ``stgs ablate`` run, with the paper's nuScenes numbers beside.

    python benchmarks/ablation_tables.py stgs_ablation/ablation.json > tables.md

Each cell is the mean over the seeds of a row and, with several seeds, +- half their range (percent).
The paper's figures are nuScenes validation numbers (ST-GS, ICRA 2026, Tables II-V); ours come from the
synthetic world, so only the direction of each difference can be compared, not the values.
"""

from __future__ import annotations

import json
import math
import sys

PAPER = {  # (IoU, mIoU) from the paper's Tables III-V
    "baseline": (29.83, 19.10), "gga": (30.91, 19.85), "vga": (30.97, 19.92), "gisa": (31.51, 20.27),
    "gatf_t2": (32.01, 20.82), "gatf_t3": (32.88, 21.43),
    "loose_t3": (32.11, 21.11), "tight_t3": (32.44, 21.13), "coupled_t3": (32.88, 21.43),
}
PAPER_STCV = {"baseline": (6.52, 1.59, 12.71), "coupled_t3": (4.47, 1.03, 8.53)}  # Table II: GaussianFormer, ST-GS


def summary(results: list) -> dict:
    rows: dict = {}
    for r in results:
        rows.setdefault(r["row"], []).append(r)
    out = {}
    for name, rs in rows.items():
        cell = {}
        for k in ("iou", "miou", "mstcv", "minstcv", "maxstcv"):
            v = [100 * r[k] for r in rs if r[k] is not None and not (isinstance(r[k], float) and math.isnan(r[k]))]
            cell[k] = (sum(v) / len(v), (max(v) - min(v)) / 2, len(v)) if v else None
        out[name] = cell
    return out


def fmt(c) -> str:
    if c is None:
        return "-"
    mean, half, n = c
    return f"{mean:.2f}" if n == 1 else f"{mean:.2f} +- {half:.2f}"


def tables(results: list, only=None) -> str:
    """The Markdown tables of ``results`` (``stgs ablate``'s entries): Tables III, IV, V, the GTFF variant and II,
    each left out where none of its rows ran, or only those whose names ``only`` lists (``"III"``, ``"IV"``, ``"V"``,
    ``"GTFF"``, ``"II"``)."""
    s = summary(results)
    # the paper's "tight, tau = 3" row is gatf_t3 here
    if "gatf_t3" in s:
        s.setdefault("tight_t3", s["gatf_t3"])

    def wanted(key, needs):  # a table is shown where a row of its own ran (not only the row it shares)
        return (only is None or key in only) and any(n in s for n in needs)

    def block(title, names, labels, paper=True):
        lines = [f"### {title}", "", "| row | IoU | mIoU | paper IoU | paper mIoU |",
                 "| --- | ---: | ---: | ---: | ---: |"]
        for n, label in zip(names, labels):
            if n in s:
                p = [f"{x:.2f}" for x in PAPER[n]] if paper and n in PAPER else ["-", "-"]
                lines.append(f"| {label} | {fmt(s[n]['iou'])} | {fmt(s[n]['miou'])} | {p[0]} | {p[1]} |")
        return "\n".join(lines) + "\n"

    blocks = [  # (key, title, rows, their labels, the rows that show it, the paper's columns)
        ("III", "Table III: GISA components (tau = 1)", ["baseline", "gga", "vga", "gisa"],
         ["baseline (GaussianFormer key points)", "GGA only", "VGA only", "GISA (GGA + VGA + GSFA)"],
         ["baseline", "gga", "vga"], True),
        ("IV", "Table IV: sequence length (ours: GISA + tight GATF; the paper's rows use its final model)",
         ["gisa", "gatf_t2", "gatf_t3"], ["1", "2", "3"], ["gatf_t2", "gatf_t3"], True),
        ("V", "Table V: fusion mode (tau = 3)", ["loose_t3", "tight_t3", "coupled_t3"], ["loose", "tight", "coupled"],
         ["loose_t3", "coupled_t3"], True),
        ("GTFF", "GTFF variant (tight, tau = 3; not in the paper)", ["gatf_t3", "history_t3"],
         ['gtff="paper"', 'gtff="history"'], ["history_t3"], False),
    ]
    parts = [block(title, names, labels, paper) for key, title, names, labels, needs, paper in blocks
             if wanted(key, needs)]
    stcv = ("baseline", "gisa", "gatf_t3", "coupled_t3")
    if wanted("II", stcv):
        lines = ["### Table II: temporal consistency (lower is better)", "",
                 "| row | mSTCV | minSTCV | maxSTCV | paper mSTCV | paper minSTCV | paper maxSTCV |",
                 "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for n in stcv:
            if n in s:
                p = [f"{x:.2f}" for x in PAPER_STCV[n]] if n in PAPER_STCV else ["-", "-", "-"]
                lines.append(f"| {n} | {fmt(s[n]['mstcv'])} | {fmt(s[n]['minstcv'])} | {fmt(s[n]['maxstcv'])} | "
                             f"{p[0]} | {p[1]} | {p[2]} |")
        parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


if __name__ == "__main__":
    with open(sys.argv[1]) as fh:
        print(tables(json.load(fh)))
