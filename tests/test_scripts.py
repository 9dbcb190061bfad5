"""The shell scripts under benchmarks/: each parses, and pack_peers.sh refuses what is not a GaussianFormer
checkout before it downloads anything."""

import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = sorted((ROOT / "benchmarks").glob("*.sh"))


def test_there_are_scripts():
    assert {p.name for p in SCRIPTS} >= {"build_peers.sh", "device_run.sh", "pack_peers.sh"}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_parses(script):
    res = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr


def test_pack_peers_refuses_a_folder_that_is_no_checkout(tmp_path):
    out = tmp_path / "out"
    (out / "gf").mkdir(parents=True)
    (out / "gf" / "keep").write_text("an earlier pack")
    res = subprocess.run(["bash", str(ROOT / "benchmarks" / "pack_peers.sh"), str(tmp_path / "nothing"), str(out)],
                         capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == 2 and "neither a GaussianFormer checkout nor a git directory" in res.stderr
    assert not (out / "sp").exists()
    assert (out / "gf" / "keep").exists()  # refused before anything under OUT is replaced


def test_build_peers_refuses_a_folder_that_is_no_checkout(tmp_path):
    res = subprocess.run(["bash", str(ROOT / "benchmarks" / "build_peers.sh"), str(tmp_path)], capture_output=True,
                         text=True)
    assert res.returncode == 2 and "a GaussianFormer checkout?" in res.stderr
