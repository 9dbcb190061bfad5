"""Registers per thread and theoretical occupancy of every CUDA kernel, without a GPU.

    python benchmarks/kernel_registers.py [--arch 90] [module ...]

Compiles each kernel module ahead of time with Warp's bundled NVRTC (as tests/test_codegen.py does), at the
block size its op launches it with, and reads each kernel's register count from the cubin (the
EIATTR_REGCOUNT entries of its ``.nv.info`` section). The occupancy is the theoretical one of a Hopper SM
(65,536 registers, 64 warps, 32 blocks; registers allocated per warp in units of 256), the figure Nsight
Compute reports as "Theoretical Occupancy". Useful to see what a kernel change does to register pressure
before a GPU run; its figures matched Nsight Compute's on the same cubins.
"""

from __future__ import annotations

import argparse
import glob
import importlib
import os
import struct
import tempfile

from stgs_kernels._warp import KERNEL_MODULES

# every kernel module -> the block size of its launches: Warp's default (256) for plain launches, the
# ``LAUNCH_BLOCK_DIM`` a module declares for tiled ones. tests/test_codegen.py compiles the same list.
MODULES = {
    f"stgs_kernels.{name}": getattr(importlib.import_module(f"stgs_kernels.{name}"), "LAUNCH_BLOCK_DIM", 256)
    for name in KERNEL_MODULES["cuda"]
}
EIATTR_REGCOUNT = 0x2F


def cubin_registers(path: str) -> dict:
    """{kernel symbol: registers per thread} of a CUDA cubin (ELF64)."""
    with open(path, "rb") as fh:
        b = fh.read()
    if b[:5] != b"\x7fELF\x02":
        raise ValueError(f"{path} is not a 64-bit ELF cubin")
    shoff, = struct.unpack_from("<Q", b, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", b, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", b, shoff + i * shentsize) for i in range(shnum)]

    def cstr(offset):
        return b[offset: b.index(b"\0", offset)].decode()

    names = {cstr(sections[shstrndx][4] + s[0]): s for s in sections}
    symtab, strtab, info = names[".symtab"], names[".strtab"], names[".nv.info"]

    def symbol(i):
        st_name, = struct.unpack_from("<I", b, symtab[4] + 24 * i)
        return cstr(strtab[4] + st_name)

    out, off, end = {}, info[4], info[4] + info[5]
    while off < end:
        fmt, attr = b[off], b[off + 1]
        if fmt == 4:  # EIFMT_SVAL: u16 size, then the payload
            size, = struct.unpack_from("<H", b, off + 2)
            if attr == EIATTR_REGCOUNT:
                sym, regs = struct.unpack_from("<II", b, off + 4)
                out[symbol(sym)] = regs
            off += 4 + size
        elif fmt in (2, 3):  # EIFMT_BVAL / EIFMT_HVAL: a 2-byte value
            off += 4
        else:  # EIFMT_NVAL: no value
            off += 2
    return out


def occupancy(registers: int, block_dim: int) -> float:
    """Theoretical occupancy (resident warps / 64) of a Hopper SM for this register count and block size."""
    warps = -(-block_dim // 32)
    per_warp = -(-max(registers, 1) * 32 // 256) * 256
    blocks = min(32, (65536 // per_warp) // warps, 64 // warps)
    return blocks * warps / 64


def compile_module(name: str, module_dir: str, arch: int = 90, block_dim: int = 256) -> list:
    """Compile kernel module ``name`` ahead of time for sm_``arch`` at ``block_dim`` threads a block (Warp's
    bundled NVRTC, no GPU needed) into ``module_dir``; returns the files written."""
    import warp as wp

    import stgs_kernels  # noqa: F401  (configures Warp)

    module = importlib.import_module(name)
    wp.init()
    options = wp.get_module(name).options
    saved = options["block_dim"]
    options["block_dim"] = block_dim
    try:
        return wp.compile_aot_module(module, arch=arch, module_dir=module_dir, use_ptx=False)
    finally:
        options["block_dim"] = saved


def module_registers(name: str, arch: int = 90, block_dim: int = 256) -> dict:
    """{kernel symbol: registers} of one kernel module compiled for ``arch`` at ``block_dim``."""
    with tempfile.TemporaryDirectory() as d:
        compile_module(name, d, arch, block_dim)
        regs = {}
        for path in glob.glob(os.path.join(d, "*.cubin")):
            regs.update(cubin_registers(path))
        return regs


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("modules", nargs="*", default=list(MODULES))
    p.add_argument("--arch", type=int, default=90)
    args = p.parse_args()
    print(f"{'registers':>9}  {'block':>5}  {'occupancy':>9}  "
          f"kernel (sm_{args.arch}; each generic kernel has a float32 "
          f"and a float64 instance)")
    for name in args.modules:
        block = MODULES.get(name, 256)
        for kernel, regs in sorted(module_registers(name, args.arch, block).items()):
            short = kernel.replace("_cuda_kernel_forward", "")
            print(f"{regs:>9}  {block:>5}  {occupancy(regs, block):>8.1%}  {name.split('.')[-2]}.{short}")


if __name__ == "__main__":
    main()
