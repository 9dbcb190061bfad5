"""Regenerate the tables the docs show from the committed JSON they come from, so that no figure is typed by hand.

    python docs/tables.py           # rewrite the tables in place (README.md)
    python docs/tables.py --check   # exit 1, naming the table, where a file differs from its JSON

The demo table: one row per ``docs/demo/metrics*.json`` (``stgs demo`` writes ``metrics.json``; the other seeds'
runs are kept as ``metrics_seed<N>.json``), between the markers ``<!-- demo-table -->`` and
``<!-- /demo-table -->`` of the README. ``tests/test_docs.py`` runs the check.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEMO = os.path.join(ROOT, "docs", "demo")
# the classes the synthetic world has, in the names metrics.json uses
DEMO_CLASSES = ("driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation")
START, END = "<!-- demo-table -->", "<!-- /demo-table -->"


def _number(v, digits: int) -> str:
    return f"{v:.{digits}f}" if isinstance(v, (int, float)) else "-"


def demo_table(runs: list) -> str:
    """The Markdown table of ``runs`` (metrics.json contents), ordered by seed."""
    head = ["`stgs demo`", "IoU", "mIoU", "mSTCV", *DEMO_CLASSES]
    lines = ["| " + " | ".join(head) + " |", "| --- |" + " ---: |" * (len(head) - 1)]
    for m in sorted(runs, key=lambda m: m["seed"]):
        label = f"`--seed {m['seed']}`" + (" (the default)" if m["seed"] == 0 else "")
        cells = [label, _number(m["iou"], 3), _number(m["miou"], 3), _number(m["mstcv"], 3)]
        cells += [_number(m["per_class"].get(c), 2) for c in DEMO_CLASSES]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def demo_runs(folder: str = DEMO) -> list:
    """The contents of every ``metrics*.json`` in ``folder``."""
    runs = []
    for path in sorted(glob.glob(os.path.join(folder, "metrics*.json"))):
        with open(path) as fh:
            runs.append(json.load(fh))
    return runs


def replace_between(text: str, body: str, start: str = START, end: str = END) -> str:
    """``text`` with what stands between the markers replaced by ``body`` (``ValueError`` without them)."""
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"markers {start} ... {end} not found")
    return text[:i + len(start)] + "\n" + body + "\n" + text[j:]


def main(argv=None) -> int:
    """Rewrite (or with ``--check`` compare) the tables; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only compare; exit 1 where a table is stale")
    args = p.parse_args(argv)
    readme = os.path.join(ROOT, "README.md")
    with open(readme) as fh:
        text = fh.read()
    new = replace_between(text, demo_table(demo_runs()))
    if new == text:
        return 0
    if args.check:
        print("README.md: the demo table differs from docs/demo/metrics*.json (run python docs/tables.py)",
              file=sys.stderr)
        return 1
    with open(readme, "w") as fh:
        fh.write(new)
    print("README.md: demo table rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main())
