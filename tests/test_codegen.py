"""Every kernel module must generate and compile CUDA code (sm_90) even on a machine without a GPU."""

import os

import pytest

from helpers import load_benchmark

_registers = load_benchmark("kernel_registers")
MODULES, compile_module = _registers.MODULES, _registers.compile_module

KERNEL_MODULES = list(MODULES)
pytestmark = pytest.mark.slow  # nvcc-free CUDA code generation of every module: minutes on a cold kernel cache


@pytest.mark.parametrize("name", KERNEL_MODULES)
def test_cuda_codegen(name, tmp_path):
    # Warp's default block size, and for modules launched tiled also the block size their op launches them
    # with (tile reductions generate different code for one warp than for several)
    for block_dim in sorted({256, MODULES[name]}):
        files = compile_module(name, str(tmp_path / str(block_dim)), block_dim=block_dim)
        assert files, "no files written"
        assert any(str(f).endswith((".cubin", ".ptx")) for f in files), files


def test_tiled_block_sizes_match_the_ops():
    from stgs_kernels.sampling import custom_ops
    from stgs_kernels.sparse_conv import gemm_kernels

    assert MODULES["stgs_kernels.sampling.backward_kernels"] == custom_ops.BACKWARD_LANES == 32
    assert MODULES["stgs_kernels.sparse_conv.gemm_kernels"] == gemm_kernels.GEMM_THREADS == 128
    # every kernel module of the package is listed (and so compiled here and by compile_kernels on CUDA)
    import glob
    root = os.path.join(os.path.dirname(__file__), "..", "stgs_kernels")
    found = {os.path.relpath(p, os.path.join(root, "..")).replace(os.sep, ".")[:-3]
             for p in glob.glob(os.path.join(root, "*", "*kernels.py"))}
    assert found == set(MODULES)


def test_register_counts_read_from_the_cubin():
    # benchmarks/kernel_registers.py reads registers per kernel from the AOT cubin (no GPU): every kernel of
    # the tiled sampling backward must be found, with a count a CUDA thread can have, and the occupancy
    # formula must reproduce Nsight Compute's theoretical occupancy for these register counts
    from kernel_registers import module_registers, occupancy

    regs = module_registers("stgs_kernels.sampling.backward_kernels", block_dim=32)
    # the full kernel and the two geometry-only ones, and the CPU's untiled twins of the first two, each for
    # float32, float64 and float32 with float16 / bfloat16 features
    assert len(regs) == 20, regs
    names = ("sample_backward_kernel", "sample_geometry_backward_kernel", "sample_geometry_lane_backward_kernel",
             "sample_backward_serial_kernel", "sample_geometry_backward_serial_kernel")
    assert all(k.startswith(names) and 16 <= v <= 255 for k, v in regs.items()), regs
    for name in names:
        assert sum(k.startswith(name + "_") for k in regs) == 4, regs
    assert occupancy(168, 32) == 0.1875 and occupancy(106, 256) == 0.25 and occupancy(32, 256) == 1.0
