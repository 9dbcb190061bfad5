"""Every kernel module must generate and compile CUDA code (sm_90) even on a machine without a GPU."""

import importlib

import pytest
import warp as wp

import stgs_kernels  # noqa: F401  (configures Warp)

KERNEL_MODULES = ["stgs_kernels.splat.kernels", "stgs_kernels.sampling.kernels",
                  "stgs_kernels.sampling.backward_kernels", "stgs_kernels.sparse_conv.kernels",
                  "stgs_kernels.render.kernels"]
# modules launched tiled: also compiled at the block size their op launches them with (tile reductions
# generate different code for one warp than for several)
TILED = {"stgs_kernels.sampling.backward_kernels": 32}


@pytest.mark.parametrize("name", KERNEL_MODULES)
def test_cuda_codegen(name, tmp_path):
    module = importlib.import_module(name)
    wp.init()
    files = wp.compile_aot_module(module, arch=90, module_dir=tmp_path / "default")
    assert files, "no files written"
    assert any(str(f).endswith((".cubin", ".ptx")) for f in files), files
    if name in TILED:
        options = wp.get_module(name).options
        saved = options["block_dim"]
        options["block_dim"] = TILED[name]
        try:
            files = wp.compile_aot_module(module, arch=90, module_dir=tmp_path / "tiled")
        finally:
            options["block_dim"] = saved
        assert any(str(f).endswith((".cubin", ".ptx")) for f in files), files


def test_tiled_block_sizes_match_the_ops():
    from stgs_kernels.sampling import op

    assert op.BACKWARD_LANES == TILED["stgs_kernels.sampling.backward_kernels"]
