"""Prebuild every kernel module for a Hopper GPU here (no GPU needed), laid out as Warp's kernel cache.

    python benchmarks/cuda_cache.py [--arch 90] [--out .cuda_cache.tar.xz]

GPU time is scarce and a GPU machine starts with an empty kernel cache, so its first launches compile every
module (the cuBLASDx GEMMs of ``sparse_conv.gemm_kernels`` take minutes). This script compiles each module
of ``kernel_registers.MODULES`` ahead of time with Warp's bundled NVRTC, at the block size its op launches
it with, into ``wp_<module>_<hash>/`` directories (the ones Warp's own cache would use), packed as one
xz tarball (the GEMM cubin is 17 MB, packed < 1 MB). Carry it to the GPU machine;
``benchmarks/device_run.sh`` unpacks it into the kernel cache before anything runs, and Warp then loads
these cubins instead of compiling (same Warp version, code and options give the same hash, whatever the
machine; anything else is simply compiled there as usual).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tarfile
import tempfile
import time

from kernel_registers import MODULES, compile_module


def prebuild(out: str, arch: int = 90) -> list:
    """Compile every module for sm_``arch`` into cache-layout directories under ``out``; returns them."""
    os.makedirs(out, exist_ok=True)
    dirs = []
    for name, block_dim in MODULES.items():
        t0 = time.time()
        with tempfile.TemporaryDirectory() as tmp:
            for path in compile_module(name, tmp, arch, block_dim):
                stem = os.path.basename(str(path)).split(f".sm{arch}")[0]  # wp_<module>_<hash>
                dest = os.path.join(out, stem)
                shutil.rmtree(dest, ignore_errors=True)
                os.makedirs(dest)
                for f in os.listdir(tmp):
                    if f.startswith(stem + ".") and not f.endswith((".cu", ".cpp")):  # cubin and meta
                        shutil.copy(os.path.join(tmp, f), dest)
                dirs.append(dest)
        print(f"{name} (block {block_dim}): {time.time() - t0:.0f} s -> {dirs[-1]}", flush=True)
    return dirs


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", type=int, default=90)
    p.add_argument("--out", default=".cuda_cache.tar.xz")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        dirs = prebuild(tmp, args.arch)
        with tarfile.open(args.out, "w:xz") as tar:
            for d in dirs:
                tar.add(d, arcname=os.path.basename(d))
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
