#!/usr/bin/env bash
# One call on the GPU machine: the whole test suite (CPU and CUDA), every kernel benchmark, then a profile
# of each op, then the nuScenes-size model. Most important first, so that a call cut short still brings back the test log.
# Usage there (after a warp-lang wheel is installed or unpacked on that machine, its path in /root/devwarp/env):
#   . /root/devwarp/env && bash benchmarks/device_run.sh [quick] [chunk sizes to sweep...]
# "quick" (for a short device budget): only the CUDA tests, 10 timed runs, one reference run.
# Every stage has a time limit (T_TESTS, T_BENCH, T_MODEL seconds), so one stage cannot eat the whole call.
# VARIANTS="default gather_chunk=128 ..." times benchmarks/variants.py's switches on the peers.py rows in V_ROWS
# (default daf) right after the tests, and BASE_TREE=DIR (an earlier tree's stgs_kernels unpacked there, carried
# in an ignored folder) adds its default run beside them, T_VARIANT seconds each (V_ARGS: more peers.py arguments).
# PEERS=DIR (benchmarks/pack_peers.sh's output, carried) builds GaussianFormer's ops from DIR/gf in the background
# while the tests run, unpacks spconv from DIR/sp, and runs benchmarks/peers.py beside them after the variants
# (T_PEERS seconds, P_ARGS: more peers.py arguments, e.g. --rows splat_a,daf or --host-profile DIR).
# NCU="--rows splat_a,prob_a" profiles, right after the peers' build, the kernels of one warm fwd and one fwd+bwd
# call of our drop-ins and the peers (peers.py --profiler-range compat,peer) with Nsight Compute into ncu.txt
# (NCU_KERNELS: the kernel-name regex, NCU_SECTIONS: its sections; T_NCU seconds).
# SKIP="splat model ..." leaves out the named ops' benchmarks and profiles (tests, floors, splat, sampling,
# sparse_conv, deform_conv (its profiles), attention, model, amp = the model's bf16 run), e.g. those whose code did not change since the last run.
set -uo pipefail
quick=0
if [ "${1:-}" = quick ]; then quick=1; shift; fi
tests=(tests); reps=(); mreps=()
# (test_codegen's names say cuda too, but it only compiles for sm_90 without a GPU, as every CI run does: left out)
[ $quick = 1 ] && tests=(tests -k "cuda and not codegen") && reps=(--repeats 10 --reference-repeats 1) && mreps=(--repeats 3)
# TESTS="tests/test_sampling.py -k cuda" replaces the pytest arguments
[ -n "${TESTS:-}" ] && read -r -a tests <<< "$TESTS"
skip=" ${SKIP:-} "
want() { [[ "$skip" != *" $1 "* ]]; }
out=${OUT:-/tmp/out}
# the device tool brings back at most 8 files: every stage writes into $work, packed into $out/results.tgz
# after each stage (so that a call cut short still returns what it finished)
work=$(mktemp -d)
mkdir -p "$out"
pack() { tar czf "$out/results.tgz" -C "$work" .; }
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
# kernels prebuilt without a GPU (benchmarks/cuda_cache.py; carry .cuda_cache.tar.xz): loaded instead of compiled
if [ -f .cuda_cache.tar.xz ]; then
  # (the last line: Warp may print its banner however quiet it is told to be)
  cache=$(python3 -c "import warp as wp; wp.config.log_level = wp.LOG_WARNING; wp.init(); print(wp.config.kernel_cache_dir)" | tail -1)
  mkdir -p "$cache" && tar xJf .cuda_cache.tar.xz -C "$cache" && echo "prebuilt kernels unpacked into $cache"
fi
build_pid=
if [ -n "${PEERS:-}" ]; then
  [ -f "$PEERS/sp/install.sh" ] && . "$PEERS/sp/install.sh" /tmp/peers_site
  if [ -d "$PEERS/gf" ]; then
    rm -rf /tmp/gf && cp -r "$PEERS/gf" /tmp/gf
    bash benchmarks/build_peers.sh /tmp/gf > "$work/build_peers.log" 2>&1 &
    build_pid=$!
  fi
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$work/gpu.txt"
lscpu | grep -m1 "Model name" | tee -a "$work/gpu.txt"
if want tests; then
  timeout ${T_TESTS:-420} python3 -m pytest -q -p no:cacheprovider "${tests[@]}" 2>&1 | tee "$work/pytest.log" | tail -25
  pack
fi
# the peers' build ends before anything is timed
gf=()
if [ -n "$build_pid" ]; then
  wait "$build_pid" && gf=(--gaussianformer /tmp/gf); cat "$work/build_peers.log"
fi
if [ -n "${NCU:-}" ]; then
  sections=()
  for sec in ${NCU_SECTIONS:-SpeedOfLight Occupancy LaunchStats WarpStateStats SchedulerStats MemoryWorkloadAnalysis_Tables SourceCounters}; do
    sections+=(--section "$sec")
  done
  timeout ${T_NCU:-200} ncu --clock-control none --profile-from-start off --nvtx "${sections[@]}" \
    -k "regex:${NCU_KERNELS:-render|splat_gather|splat_backward|probabilistic_finish|tile_bins|duplicateWithKeys|preprocess}" \
    -o "$work/ncu" python3 benchmarks/peers.py "${gf[@]}" --repeats 3 --profiler-range compat,peer $NCU \
    > "$work/ncu_run.log" 2>&1
  tail -5 "$work/ncu_run.log"
  ncu -i "$work/ncu.ncu-rep" --page details --print-units base > "$work/ncu.txt" 2>&1 && rm -f "$work/ncu.ncu-rep"
  grep -c "^  [a-zA-Z_]" "$work/ncu.txt"; pack
fi
for v in ${VARIANTS:-}; do
  timeout ${T_VARIANT:-60} python3 benchmarks/variants.py "$v" --rows "${V_ROWS:-daf}" ${V_ARGS:-} --json "$work/variant_$v.json" \
    2>&1 | tee -a "$work/variants.log" | grep -v "^Module"; pack
done
[ -n "${BASE_TREE:-}" ] && { PYTHONPATH=$BASE_TREE:$PYTHONPATH timeout ${T_VARIANT:-60} python3 benchmarks/variants.py \
  default --rows "${V_ROWS:-daf}" ${V_ARGS:-} --json "$work/variant_base.json" 2>&1 | tee -a "$work/variants.log" | grep -v "^Module"; pack; }
if [ -n "${PEERS:-}" ]; then
  timeout ${T_PEERS:-300} python3 benchmarks/peers.py "${gf[@]}" --markdown --json "$work/peers.json" ${P_ARGS:-} 2>&1 \
    | tee "$work/peers.log" | grep -v "^Module"
  pack
fi
# what the daf row's forward cannot get under: its tap reads alone (benchmarks/floors.py)
want floors && { timeout ${T_FLOORS:-90} python3 benchmarks/floors.py --device cuda "${reps[@]:0:2}" \
  --json "$work/floors.json" 2>&1 | tee "$work/floors.log" | grep -v "^Module"; pack; }
want splat && { timeout ${T_BENCH:-150} python3 benchmarks/splat.py --device cuda "${reps[@]}" --reference-workloads a \
  --json "$work/splat_cuda.json" 2>&1 | tee "$work/bench.log"; pack; }
want sampling && { timeout ${T_BENCH:-150} python3 benchmarks/sampling.py --device cuda "${reps[@]}" --json "$work/sampling_cuda.json" \
  2>&1 | tee "$work/bench_sampling.log"; pack; }
want sparse_conv && { timeout ${T_BENCH:-150} python3 benchmarks/sparse_conv.py --device cuda "${reps[@]}" --algorithms gemm,implicit,per_offset \
  --json "$work/sparse_conv_cuda.json" 2>&1 | tee "$work/bench_sparse_conv.log"; pack; }
for op in splat sampling sparse_conv; do
  want $op && { timeout ${T_BENCH:-150} python3 benchmarks/profile_ops.py $op > "$work/profile_$op.txt" 2>&1; pack; }
done
# the deformable convolution's stage-3 layer in both precisions (its bf16 forward+backward was host-bound)
for dt in fp32 bf16; do
  want deform_conv && { timeout ${T_BENCH:-150} python3 benchmarks/profile_ops.py deform_conv --dtype $dt \
    > "$work/profile_deform_conv_$dt.txt" 2>&1; pack; }
done
grep -h "^==" "$work"/profile_*.txt
want attention && { timeout ${T_BENCH:-150} python3 benchmarks/attention.py --device cuda --preset nuscenes \
  "${reps[@]:0:2}" --json "$work/attention_cuda.json" 2>&1 | tee "$work/bench_attention.log" | grep -v "^Module"; pack; }
amps=("" --amp); want amp || amps=("")
# the model's ops on CUDA first (fast): which of them wait for the GPU, with the plans CUDA takes
want model && { timeout ${T_MODEL:-150} python3 benchmarks/model.py --preset nuscenes --set 'image_size=[64, 96]' \
  --count-ops --json "$work/model_ops_cuda.json" 2>&1 | tee -a "$work/bench_model.log" | grep "^=="; pack; }
want model && for amp in "${amps[@]}"; do
  timeout ${T_MODEL:-150} python3 benchmarks/model.py --preset nuscenes $amp --profile "${mreps[@]}" --json "$work/model_cuda${amp}.json" 2>&1 \
    | tee -a "$work/bench_model.log" | grep -A4 "^ST-GS\|^== profile"
  pack
done
# optional chunk-size sweep of the Warp splatting op alone (the run above uses the op's own choice)
for c in "$@"; do
  python3 benchmarks/splat.py --device cuda --chunk-size "$c" --reference-workloads "" \
    --json "$work/splat_cuda_chunk$c.json" 2>&1 | tail -4 | tee -a "$work/bench_chunks.log"
done
pack
