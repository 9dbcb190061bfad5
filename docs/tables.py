"""Regenerate the tables the docs show from the committed JSON they come from, so that no figure is typed by hand.

    python docs/tables.py           # rewrite the tables in place (README.md, BENCHMARKS.md, RESULTS.md)
    python docs/tables.py --check   # exit 1, naming the table, where a file differs from its JSON

Each table stands between the markers ``<!-- NAME -->`` and ``<!-- /NAME -->`` of its page:

- ``demo-table`` (README): one row per ``docs/demo/metrics*.json`` (``stgs demo`` writes ``metrics.json``; the
  other seeds' runs are kept as ``metrics_seed<N>.json``).
- the benchmark and ablation tables (README, BENCHMARKS.md, RESULTS.md): from the result files that
  ``results/current.json`` names, one entry per table: ``{"file": path, "commit": ..., "note": ...}`` (``commit``
  where the file predates result files that record their own). A new run is made current by pointing its entry at
  the new file and running this script; the older files stay in ``results/`` and in git.

``tests/test_docs.py`` runs the check.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEMO = os.path.join(ROOT, "docs", "demo")
CURRENT = os.path.join(ROOT, "results", "current.json")
# the classes the synthetic world has, in the names metrics.json uses
DEMO_CLASSES = ("driveable_surface", "other_flat", "sidewalk", "terrain", "manmade", "vegetation")
START, END = "<!-- demo-table -->", "<!-- /demo-table -->"


def _number(v, digits: int) -> str:
    return f"{v:.{digits}f}" if isinstance(v, (int, float)) else "-"


def _ms(v) -> str:
    """A time in ms: 3 significant figures, thousands separated."""
    if not isinstance(v, (int, float)):
        return "-"
    if v >= 100:
        return f"{v:,.0f}" if v >= 1000 else f"{v:.1f}"
    return f"{v:.2f}"


def _ratio(peer, ours) -> str:
    if not isinstance(peer, (int, float)) or not isinstance(ours, (int, float)) or ours <= 0:
        return "-"
    return f"{peer / ours:.1f}x"


def _prose(text: str) -> str:
    """A generated sentence wrapped at 120 characters, as the pages' hand-written lines are."""
    return textwrap.fill(text, width=120, break_long_words=False, break_on_hyphens=False)


def _table(head: list, rows: list, right_from: int = 1) -> str:
    align = ["---"] * right_from + ["---:"] * (len(head) - right_from)
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ the demo


def demo_table(runs: list) -> str:
    """The Markdown table of ``runs`` (metrics.json contents), ordered by seed."""
    head = ["`stgs demo`", "IoU", "mIoU", "mSTCV", *DEMO_CLASSES, "training s"]
    lines = ["| " + " | ".join(head) + " |", "| --- |" + " ---: |" * (len(head) - 1)]
    for m in sorted(runs, key=lambda m: m["seed"]):
        label = f"`--seed {m['seed']}`" + (" (the default)" if m["seed"] == 0 else "")
        cells = [label, _number(m["iou"], 3), _number(m["miou"], 3), _number(m["mstcv"], 3)]
        cells += [_number(m["per_class"].get(c), 2) for c in DEMO_CLASSES]
        cells.append(_number(m.get("train_seconds"), 0))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def demo_runs(folder: str = DEMO) -> list:
    """The contents of every ``metrics*.json`` in ``folder``."""
    runs = []
    for path in sorted(glob.glob(os.path.join(folder, "metrics*.json"))):
        with open(path) as fh:
            runs.append(json.load(fh))
    return runs


# ------------------------------------------------------------------------------------------------ benchmarks


def _source_line(entry: dict, data: dict) -> str:
    """Where a table's figures come from: device, date, commit, command and the file."""
    commit = entry.get("commit") or data.get("commit") or "?"
    command = entry.get("command") or data.get("command")
    parts = [f"{data.get('device', '?')}", f"torch {data.get('torch', '?')}", data.get("date", "?"), f"commit {commit}"]
    line = "Measured on " + ", ".join(parts)
    if command:
        line += f"; `{command}`"
    line += f"; [`{entry['file']}`]({entry['file']})."
    if entry.get("note"):
        line += " " + entry["note"]
    return line


# (row, label from the row's sizes, the peer's impl, ours)
PEER_ROWS = (
    ("splat_a", "additive splat, {K:,} Gaussians (GaussianFormer / `compat.gaussianformer.LocalAggregator`)", "peer",
     "compat"),
    ("splat_b", "the same, {K:,} Gaussians", "peer", "compat"),
    ("prob_a", "probabilistic splat, {K:,} Gaussians (GaussianFormer-2 / `ProbLocalAggregator`)", "peer", "compat"),
    ("prob_c", "the same, scales up to 1.8 m, 4 sigma", "peer", "compat"),
    ("daf", "deformable aggregation, {Q:,} x {P} points, 6 cameras, 4 levels (Sparse4D / `compat.sparse4d`)", "peer",
     "compat.sparse4d"),
    ("daf_proj", "the same from 3D points (GaussianFormer's projection + the op / `sample_multiview`)", "peer",
     "sample_multiview"),
    ("subm", "submanifold conv {C} -> {C}, k 5, {K:,} Gaussians, rulebook per call (spconv 2.3.8 / "
     "`SubmanifoldConv3d`)", "spconv", "SubmanifoldConv3d"),
    ("subm", "the same, spconv-triton 1.0.0", "spconv_triton", "SubmanifoldConv3d"),
    ("subm", "the same, our rulebook reused (spconv 2.3.8)", "spconv", "rulebook reused"),
    # peers.py --half: our drop-ins with half payloads beside the peer's float32 (spconv's float16)
    ("splat_a", "additive splat, bfloat16 semantics (GaussianFormer float32)", "peer", "compat bfloat16"),
    ("prob_a", "probabilistic splat, bfloat16 semantics (GaussianFormer-2 float32)", "peer", "compat bfloat16"),
    ("daf", "deformable aggregation, bfloat16 features (Sparse4D float32)", "peer", "compat.sparse4d bfloat16"),
    ("daf_proj", "the same from 3D points, bfloat16 features", "peer", "sample_multiview bfloat16"),
    ("subm", "submanifold conv, float16 (spconv 2.3.8 float16)", "spconv float16", "SubmanifoldConv3d float16"),
)


def _agreement(row: dict, peer_name: str) -> str:
    """The largest difference between our outputs and gradients and the peer's (relative to their scale), or
    where the peer fell back to uniform semantics in voxels that hold Gaussians, the share of those voxels."""
    fallback = row.get("fallback") or {}
    if fallback.get("peer_fallback_where_ours_has_gaussians", 0) > 0:
        return f"peer's fallback in {fallback['peer_fallback_where_ours_has_gaussians']:.1%} of voxels"
    agree = row.get("agreement") or {}
    if isinstance(agree.get(peer_name), dict):
        agree = agree[peer_name]
    worst = max((v for v in agree.values() if isinstance(v, (int, float))), default=None)
    return "-" if worst is None else f"{worst:.1e}"


def peer_table(data: dict, memory: bool = False) -> str:
    """``benchmarks/peers.py``'s JSON as peer / ours / ratio, forward and forward+backward (ms) per workload."""
    rows = []
    for key, label, peer_name, ours_name in PEER_ROWS:
        row = data["rows"].get(key)
        if row is None or peer_name not in row["impls"] or ours_name not in row["impls"]:
            continue
        peer, ours = row["impls"][peer_name], row["impls"][ours_name]
        sizes = {k: v for k, v in row.items() if isinstance(v, int)}
        cells = [label.format(**sizes),
                 f"{_ms(peer['forward_ms'])} / {_ms(peer['forward_backward_ms'])}",
                 f"{_ms(ours['forward_ms'])} / {_ms(ours['forward_backward_ms'])}",
                 f"{_ratio(peer['forward_ms'], ours['forward_ms'])} / "
                 f"{_ratio(peer['forward_backward_ms'], ours['forward_backward_ms'])}"]
        if memory:
            cells.append(f"{_ms(peer.get('forward_backward_peak_extra_mb'))} / "
                         f"{_ms(ours.get('forward_backward_peak_extra_mb'))}")
            cells.append(_agreement(row, peer_name))
        rows.append(cells)
    head = ["workload (nuScenes size)", "peer ms", "ours ms", "peer / ours"]
    if memory:
        head += ["peak MB, peer / ours", "largest difference"]
    return _table(head, rows)


def peer_graphed_table(data: dict, only=None) -> str:
    """``benchmarks/peers.py --graphed-ops --host-times``'s JSON: the peer, our drop-in eagerly and with its ops
    replayed as CUDA graphs, the ratio for the latter, and its host and kernel ms a call (forward+backward);
    ``only``: the rows to show (all by default)."""
    rows = []
    for key, label, peer_name, ours_name in PEER_ROWS:
        row = None if only is not None and key not in only else data["rows"].get(key)
        if row is None or peer_name not in row["impls"] or "graphed_ops" not in row["impls"].get(ours_name, {}):
            continue
        peer, ours = row["impls"][peer_name], row["impls"][ours_name]
        g = ours["graphed_ops"]
        host = g.get("host", {}).get("forward_backward", {})
        sizes = {k: v for k, v in row.items() if isinstance(v, int)}
        rows.append([label.format(**sizes),
                     f"{_ms(peer['forward_ms'])} / {_ms(peer['forward_backward_ms'])}",
                     f"{_ms(ours['forward_ms'])} / {_ms(ours['forward_backward_ms'])}",
                     f"{_ms(g['forward_ms'])} / {_ms(g['forward_backward_ms'])}",
                     f"{_ratio(peer['forward_ms'], g['forward_ms'])} / "
                     f"{_ratio(peer['forward_backward_ms'], g['forward_backward_ms'])}",
                     f"{_ms(host.get('host_ms'))} / {_ms(host.get('kernel_ms'))}",
                     f"{g['difference_from_eager']:.1e}"])
    return _table(["workload (nuScenes size)", "peer ms", "ours ms", "ours, graphed ops ms", "peer / graphed",
                   "graphed fwd+bwd: host / kernels ms", "graphed vs eager"], rows)


def _label(path: list) -> str:
    return ", ".join(str(p) for p in path if p not in ("rows", "impls", "dcn_rows")) or "-"


def measurements(data, path=None) -> list:
    """Every timed entry of a benchmark's JSON (a dict holding ``forward_ms``), labelled by where it sits: the
    keys leading to it and, in lists, the entries' naming fields (``row``, ``workload``, ``labels``, ``impl``,
    ``precision``)."""
    path = path or []
    found = []
    if isinstance(data, dict):
        if "forward_ms" in data:
            found.append((_label(path), data))
        for k, v in data.items():
            if isinstance(v, (dict, list)) and k != "config":
                found += measurements(v, path + [k])
    elif isinstance(data, list):
        for v in data:
            if isinstance(v, dict):
                names = [v[n] for n in ("row", "workload", "labels", "impl", "precision") if isinstance(v.get(n), str)]
                found += measurements(v, path + names)
    return found


HEAD = ["measurement", "forward ms", "forward+backward ms", "streaming frame ms", "peak MB (fwd+bwd)"]


def _cells(name: str, m: dict) -> list:
    return [name, _ms(m.get("forward_ms")), _ms(m.get("forward_backward_ms")),
            _ms(m.get("streaming_frame_ms")) if "streaming_frame_ms" in m else "-",
            _ms(m.get("forward_backward_peak_extra_mb"))]


def results_table(data: dict) -> str:
    """Every measurement of a benchmark's JSON: forward, forward+backward (ms), peak memory (MB) where recorded."""
    return _table(HEAD, [_cells(name, m) for name, m in measurements(data)])


def model_table(data: dict, label: str) -> str:
    """``benchmarks/model.py``'s JSON: a row per precision (``--amp both``) and DCN implementation (``--dcn both``),
    named after ``label``; the file's top level repeats its first row and is not shown again."""
    precisions = data.get("amp_rows") or {"": data.get("dcn_rows") or {"": data}}
    rows = []
    for precision, impls in precisions.items():
        for impl, m in impls.items():
            dcn = f"DCN by {impl}" if impl and data.get("dcn") else ""
            rows.append(_cells(", ".join(p for p in (label, precision, dcn) if p), m))
    return _table(HEAD, rows)


def deform_conv_table(data: dict) -> str:
    """``benchmarks/deform_conv.py``'s JSON: a row per layer and implementation (plan variants included), a column
    per precision, each cell forward / forward+backward ms and the forward+backward's peak MB."""
    precisions = list(dict.fromkeys(r["precision"] for r in data["rows"]))
    cells: dict = {}
    for r in data["rows"]:
        key = (r["row"], r["impl"])
        cells.setdefault(key, {})[r["precision"]] = (
            r.get("skipped") or f"{_ms(r.get('forward_ms'))} / {_ms(r.get('forward_backward_ms'))}"
            + (f" ({_ms(r['forward_backward_peak_extra_mb'])} MB)" if r.get("forward_backward_peak_extra_mb") else ""))
    rows = [[f"{row}, {impl}", *(c.get(p, "-") for p in precisions)] for (row, impl), c in cells.items()]
    return _table(["layer, implementation", *precisions], rows)


def accuracy_table(data: dict) -> str:
    """``benchmarks/accuracy.py``'s JSON: per op, per payload dtype, the largest relative difference of its outputs
    and of its gradients from float64, beside each dtype's unit roundoff (one rounding)."""
    dtypes = list(data["roundoff"])
    rows = [[name, *(f"{r[d]['output']:.1e} / {r[d]['gradients']:.1e}" for d in dtypes)]
            for name, r in data["rows"].items()]
    rows.append(["one rounding (unit roundoff)", *(f"{data['roundoff'][d]:.1e}" for d in dtypes)])
    return _table(["op: output / gradients", *dtypes], rows)


def amp_training_table(data: dict) -> str:
    """``benchmarks/amp_training.py``'s JSON: the held-out IoU and mIoU (percent) of each precision's run, its last
    training loss and its wall time, then the difference of the two."""
    rows = [[name, f"{100 * r['iou']:.2f}", f"{100 * r['miou']:.2f}", f"{r['final_loss']:.3f}",
             f"{r['seconds'] / 60:.0f} min"] for name, r in data["rows"].items()]
    rows.append(["bfloat16 autocast - float32", f"{100 * data['iou_difference']:+.2f}",
                 f"{100 * data['miou_difference']:+.2f}", "", ""])
    return _table(["run", "IoU %", "mIoU %", "last loss", "wall time"], rows)


def op_count_table(entry: dict) -> str:
    """``benchmarks/model.py --count-ops`` JSON files (``entry["files"]``: ``{label: path}``), a row each: the ops a
    streaming frame and a training step dispatch, and how many of them touch host values."""
    rows, sources = [], []
    for label, path in entry["files"].items():
        data = _read({"file": path})
        cells = [label]
        for row in ("streaming_frame", "training_step"):
            counts = data.get(row)
            cells += [f"{counts['ops']:,}", f"{sum(counts['host_values'].values()):,}"] if counts else ["-", "-"]
        rows.append(cells)
        sources.append(f"{label}: `{data.get('command', '?')}` at {data.get('commit', '?')} ([json]({path}))")
    body = _table(["tree", "streaming frame: ops", "on host values", "training step: ops", "on host values"], rows)
    line = "Counted on the CPU: " + "; ".join(sources) + "."
    if entry.get("note"):
        line += " " + entry["note"]
    return body + "\n\n" + _prose(line)


def _load_current(path: str = CURRENT) -> dict:
    with open(path) as fh:
        return json.load(fh)


def _read(entry: dict):
    with open(os.path.join(ROOT, entry["file"])) as fh:
        return json.load(fh)


def group_block(entry: dict) -> str:
    """One table of several benchmarks' JSON (``entry["files"]``: ``{label: path}``), a row per measurement
    labelled by its file's label, and the command of each file below."""
    rows, sources, first = [], [], None
    for label, path in entry["files"].items():
        data = _read({"file": path})
        first = first or data
        for name, m in measurements(data):
            rows.append([label if name == "-" else f"{label}: {name}", _ms(m.get("forward_ms")),
                         _ms(m.get("forward_backward_ms")),
                         _ms(m.get("streaming_frame_ms")) if "streaming_frame_ms" in m else "-"])
        sources.append(f"`{data.get('command', '?')}` ([json]({path}))")
    body = _table(["benchmark: measurement", "forward ms", "forward+backward ms", "streaming frame ms"], rows)
    commit = entry.get("commit") or first.get("commit") or "?"
    line = (f"Measured on {first.get('device', '?')}, torch {first.get('torch', '?')}, {first.get('date', '?')}, "
            f"commit {commit}: " + "; ".join(sources) + ".")
    if entry.get("note"):
        line += " " + entry["note"]
    return body + "\n\n" + _prose(line)


def benchmark_block(name: str, entry: dict) -> str:
    """The table (and its source line) of one entry of ``results/current.json``."""
    if entry.get("kind") == "group":
        return group_block(entry)
    if entry.get("kind") == "op_counts":
        return op_count_table(entry)
    data = _read(entry)
    kind = entry.get("kind", "results")
    if kind == "peers":
        body = peer_table(data, memory=entry.get("memory", False))
    elif kind == "peers_graphed":
        body = peer_graphed_table(data, entry.get("rows"))
    elif kind == "ablation":
        sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
        import ablation_tables

        body = ablation_tables.tables(data, only=entry.get("tables")).strip()
        return body + "\n\n" + _prose(f"From [`{entry['file']}`]({entry['file']})." + (
            " " + entry["note"] if entry.get("note") else ""))
    elif kind == "accuracy":
        body = accuracy_table(data)
    elif kind == "amp_training":
        body = amp_training_table(data)
    elif kind == "deform_conv":
        body = deform_conv_table(data)
    elif kind == "model":
        body = model_table(data, entry.get("label", "model"))
    else:
        body = results_table(data)
    return body + "\n\n" + _prose(_source_line(entry, data))


# ------------------------------------------------------------------------------------------------ pages


def replace_between(text: str, body: str, start: str = START, end: str = END) -> str:
    """``text`` with what stands between the markers replaced by ``body`` (``ValueError`` without them)."""
    i, j = text.find(start), text.find(end)
    if i < 0 or j < i:
        raise ValueError(f"markers {start} ... {end} not found")
    return text[:i + len(start)] + "\n" + body + "\n" + text[j:]


def page_tables(current: dict) -> dict:
    """``{page: [(marker name, generated body), ...]}`` for every page that shows a generated table."""
    pages: dict = {"README.md": [("demo-table", demo_table(demo_runs()))]}
    for name, entry in current.items():
        if name.startswith("_"):
            continue
        block = benchmark_block(name, entry)
        for page in entry.get("pages", ["BENCHMARKS.md"]):
            pages.setdefault(page, []).append((name, block))
    return pages


def render(text: str, blocks: list) -> str:
    """``text`` with each ``(name, body)`` placed between its markers."""
    for name, body in blocks:
        text = replace_between(text, body, f"<!-- {name} -->", f"<!-- /{name} -->")
    return text


def main(argv=None) -> int:
    """Rewrite (or with ``--check`` compare) the tables; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only compare; exit 1 where a table is stale")
    args = p.parse_args(argv)
    stale = []
    for page, blocks in page_tables(_load_current()).items():
        path = os.path.join(ROOT, page)
        with open(path) as fh:
            text = fh.read()
        new = render(text, blocks)
        if new == text:
            continue
        if args.check:
            stale.append(page)
            continue
        with open(path, "w") as fh:
            fh.write(new)
        print(f"{page}: tables rewritten")
    if stale:
        print(f"{', '.join(stale)}: a table differs from the JSON it comes from (run python docs/tables.py)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
