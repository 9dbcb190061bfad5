"""Every kernel module must generate and compile CUDA code (sm_90) even on a machine without a GPU."""

import importlib

import pytest
import warp as wp

import stgs_kernels  # noqa: F401  (configures Warp)

KERNEL_MODULES = ["stgs_kernels.splat.kernels", "stgs_kernels.sampling.kernels", "stgs_kernels.sampling.backward_kernels",
                  "stgs_kernels.sparse_conv.kernels",
                  "stgs_kernels.render.kernels"]


@pytest.mark.parametrize("name", KERNEL_MODULES)
def test_cuda_codegen(name, tmp_path):
    module = importlib.import_module(name)
    wp.init()
    files = wp.compile_aot_module(module, arch=90, module_dir=tmp_path)
    assert files, "no files written"
    assert any(str(f).endswith((".cubin", ".ptx")) for f in files), files
