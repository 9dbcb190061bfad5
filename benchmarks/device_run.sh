#!/usr/bin/env bash
# One call on the GPU machine: the whole test suite (CPU and CUDA) and the splatting benchmark.
# Usage there (after the Warp wheel is unpacked, see ../shared/tools/warp-for-device):
#   . /root/devwarp/env && bash benchmarks/device_run.sh
set -uo pipefail
out=${OUT:-/tmp/out}
mkdir -p "$out"
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
python3 -c "import torch, warp as wp; wp.init(); print('torch', torch.__version__, 'warp', wp.__version__, wp.get_cuda_devices())"
python3 -m pytest -q tests 2>&1 | tee "$out/pytest.log" | tail -15
python3 benchmarks/splat.py --device cuda --json "$out/splat_cuda.json" 2>&1 | tee "$out/bench.log"
# chunk-size sweep of the Warp op alone (the default above is the op's own choice)
for c in 16 64 128; do
  python3 benchmarks/splat.py --device cuda --chunk-size $c --reference-workloads "" \
    --json "$out/splat_cuda_chunk$c.json" 2>&1 | tail -4 | tee -a "$out/bench_chunks.log"
done
