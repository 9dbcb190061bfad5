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


def test_register_counts_read_from_the_cubin():
    # benchmarks/kernel_registers.py reads registers per kernel from the AOT cubin (no GPU): every kernel of
    # the tiled sampling backward must be found, with a count a CUDA thread can have, and the occupancy
    # formula must reproduce Nsight Compute's figures of the H100 run (BENCHMARKS.md)
    import os
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
    from kernel_registers import module_registers, occupancy

    regs = module_registers("stgs_kernels.sampling.backward_kernels", block_dim=32)
    assert len(regs) == 2, regs  # the float32 and float64 instances
    assert all(k.startswith("sample_backward_kernel") and 16 <= v <= 255 for k, v in regs.items()), regs
    assert occupancy(168, 32) == 0.1875 and occupancy(106, 256) == 0.25 and occupancy(32, 256) == 1.0
