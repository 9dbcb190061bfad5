"""The figures the docs show come from committed JSON (docs/tables.py): the README's demo table must equal the one
generated from docs/demo/metrics*.json, and (slow) the default demo rerun must reproduce that file's figures."""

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


def test_a_stale_table_is_found(tmp_path):
    runs = tables.demo_runs()
    table = tables.demo_table(runs)
    text = f"before\n{tables.START}\n{table}\n{tables.END}\nafter"
    assert tables.replace_between(text, table) == text
    changed = [{**runs[0], "iou": runs[0]["iou"] + 0.01}] + runs[1:]
    assert tables.replace_between(text, tables.demo_table(changed)) != text
    with pytest.raises(ValueError, match="markers"):
        tables.replace_between("no markers", table)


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
