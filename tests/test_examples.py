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
