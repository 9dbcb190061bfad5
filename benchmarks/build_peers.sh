#!/usr/bin/env bash
# Builds the three CUDA extensions of a GaussianFormer checkout that benchmarks/peers.py compares against,
# each with the checkout's own setup.py, in parallel:
#   bash benchmarks/build_peers.sh ~/GaussianFormer            # TORCH_CUDA_ARCH_LIST defaults to 9.0 (Hopper)
# then: python benchmarks/peers.py --gaussianformer ~/GaussianFormer
# spconv (spconv-cu126 with cumm-cu126) and spconv-triton are pip packages; peers.py uses them where installed.
set -uo pipefail
root=${1:?usage: build_peers.sh <GaussianFormer checkout>}
export TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0}
export MAX_JOBS=${MAX_JOBS:-6}
pids=()
for d in model/head/localagg model/head/localagg_prob model/encoder/gaussian_encoder/ops; do
  test -f "$root/$d/setup.py" || { echo "no $root/$d/setup.py: is $root a GaussianFormer checkout?" >&2; exit 2; }
  (cd "$root/$d" && python3 setup.py build_ext --inplace > build.log 2>&1 \
     && echo "built $d" || { echo "build failed in $d (last lines of $root/$d/build.log):"; tail -n 20 build.log; exit 1; }) &
  pids+=($!)
done
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
exit $status
