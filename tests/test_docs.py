"""The figures the docs show come from committed JSON (docs/tables.py): every generated table (the README's demo and
peer tables, BENCHMARKS.md's, RESULTS.md's) must equal the one made from its file, and (slow) the default demo
rerun must reproduce docs/demo/metrics.json's figures. The README stays short and the pages' links resolve."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "docs"))
import tables  # noqa: E402

# what the README promises of a rerun of the default demo on another machine (float sums in another order)
DEMO_TOLERANCE = 0.02


def test_readme_demo_table_is_generated_from_the_committed_metrics():
    assert tables.main(["--check"]) == 0, "run python docs/tables.py"
    runs = tables.demo_runs()
    assert any(m["seed"] == 0 for m in runs)
    with open(os.path.join(ROOT, "README.md")) as fh:
        text = fh.read()
    assert f"{next(m for m in runs if m['seed'] == 0)['iou']:.3f}" in text


def test_every_current_result_file_is_committed_and_shown():
    current = tables._load_current()
    shown = tables.page_tables(current)
    for name, entry in current.items():
        if name.startswith("_"):
            continue
        for path in entry["files"].values() if "files" in entry else [entry["file"]]:
            assert os.path.isfile(os.path.join(ROOT, path)), path
        for page in entry.get("pages", ["BENCHMARKS.md"]):
            assert name in dict(shown[page]), (name, page)
            with open(os.path.join(ROOT, page)) as fh:
                assert f"<!-- {name} -->" in fh.read(), f"{page} lacks the markers of {name}"


def test_a_stale_table_is_found(tmp_path):
    runs = tables.demo_runs()
    table = tables.demo_table(runs)
    text = f"before\n{tables.START}\n{table}\n{tables.END}\nafter"
    assert tables.replace_between(text, table) == text
    changed = [{**runs[0], "iou": runs[0]["iou"] + 0.01}] + runs[1:]
    assert tables.replace_between(text, tables.demo_table(changed)) != text
    with pytest.raises(ValueError, match="markers"):
        tables.replace_between("no markers", table)


def test_a_changed_benchmark_figure_changes_its_table():
    current = tables._load_current()
    entry = current["peers"]
    data = tables._read(entry)
    before = tables.peer_table(data)
    data["rows"]["splat_a"]["impls"]["compat"]["forward_ms"] *= 1.5
    assert tables.peer_table(data) != before
    # every timed entry of a generic result file is a row
    found = tables.measurements({"rows": [{"impl": "a", "forward_ms": 1.0, "forward_backward_ms": 2.0},
                                          {"impl": "b", "forward_ms": 3.0, "forward_backward_ms": 4.0}]})
    assert [label for label, _ in found] == ["a", "b"]
    assert "| a | 1.00 | 2.00 |" in tables.results_table({"rows": [{"impl": "a", "forward_ms": 1.0,
                                                                     "forward_backward_ms": 2.0}]})


def test_the_readme_stays_short_and_its_links_resolve():
    import re

    with open(os.path.join(ROOT, "README.md")) as fh:
        text = fh.read()
    assert len(text.encode()) <= 12 * 1024, "the README is meant to be read in ten minutes"
    pages = ["README.md", "BENCHMARKS.md", "RESULTS.md", "CHANGELOG.md"]
    pages += [os.path.join("docs", f) for f in os.listdir(os.path.join(ROOT, "docs")) if f.endswith(".md")]
    for page in pages:
        with open(os.path.join(ROOT, page)) as fh:
            body = fh.read()
        for link in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", body):
            if link.startswith(("http://", "https://")):
                continue
            target = os.path.normpath(os.path.join(ROOT, os.path.dirname(page), link))
            assert os.path.exists(target), f"{page} links to {link}, which does not exist"


@pytest.mark.slow
def test_the_default_demo_reproduces_the_committed_metrics(tmp_path):
    """``stgs demo`` as the README runs it (seed 0, 180 steps, CPU), about 2 minutes on 2 cores."""
    res = subprocess.run([sys.executable, "-m", "stgs", "demo", "--out", str(tmp_path / "demo"), "--device", "cpu",
                          "--quiet"], capture_output=True, text=True, timeout=3000)
    assert res.returncode == 0, res.stderr
    with open(tmp_path / "demo" / "metrics.json") as fh:
        got = json.load(fh)
    with open(os.path.join(ROOT, "docs", "demo", "metrics.json")) as fh:
        want = json.load(fh)
    for key in ("iou", "miou", "mstcv"):
        assert abs(got[key] - want[key]) <= DEMO_TOLERANCE, (key, got[key], want[key])
