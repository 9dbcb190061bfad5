"""Every script in examples/ runs (on the CPU here, and on CUDA where present) and prints what it promises."""

import importlib.util
import os

import pytest

EXAMPLES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples")
# small sizes where an example's default is a full nuScenes-size workload
ARGS = {"gaussianformer_swap": ["--gaussians", "2000"], "sample_multiview": ["--queries", "200"]}
OUTPUT = {"gaussianformer_swap": "grad ok: True", "sample_multiview": "of the points are seen",
          "sparse4d_swap": "grad of the features", "splat_basic": "occupied voxels", "synthetic_world": "wrote"}


def _load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", os.path.join(EXAMPLES, name + ".py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_example_is_listed():
    assert sorted(f[:-3] for f in os.listdir(EXAMPLES) if f.endswith(".py")) == sorted(OUTPUT)


@pytest.mark.parametrize("name", sorted(OUTPUT))
def test_example_runs(name, device, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # whatever an example writes lands here
    module = _load(name)
    assert module.__doc__ and "python examples/" in module.__doc__
    out_args = ["--out-dir", str(tmp_path)] if name == "synthetic_world" else []
    module.main(["--device", device.type, *ARGS.get(name, []), *out_args])
    assert OUTPUT[name] in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("debug", [False, True])
def test_examples_are_as_quiet_as_the_command_line(debug, tmp_path):
    """In a fresh process an example prints what it computed and nothing of Warp's (no banner, no module-load
    lines); ``--debug`` shows them."""
    import subprocess
    import sys

    cmd = [sys.executable, os.path.join(EXAMPLES, "splat_basic.py"), "--device", "cpu", "--out", "none.png"]
    res = subprocess.run(cmd + (["--debug"] if debug else []), capture_output=True, text=True, cwd=tmp_path,
                         timeout=600)
    assert res.returncode == 0, res.stderr
    text = res.stdout + res.stderr
    assert "occupied voxels" in text
    assert ("Warp " in text and "initialized" in text) == debug, text
