#!/usr/bin/env bash
# One GPU machine's measurements in one go, each stage under its own time limit, so that a short
# slot on a lent machine still returns the most important results first.
#
#   bash benchmarks/gpu_run.sh OUT [LIMIT_S [TAR]]      (from the repository root, ado-warp installed)
#
# Stages, in order: the whole test suite (pytest -n 16, CUDA cases included), the ADO overhead
# benchmark (proactive part's share of the M1 cycle), the semantic pipeline per frame and per cycle,
# the learned models' rollouts at other block shapes,
# each model's cycle breakdown (scripts/profile_cycle.py, auto and the alternative implementations,
# and M1's at K = 250, H = 10, where the sweep's cycle stops shrinking), Nsight Compute's view of
# the rollouts and the planner's kernels where the machine has ncu (stages ncu_m1, ncu_m2, ncu_m3;
# per line of Python: lines_m2, lines_m3, lines_critics),
# the rollout and cycle benchmarks, the pytorch_mppi peer (the `bench` extra), then with time left
# the scaling sweep, the start-up times and the 100,000-cycle soak per model. Each writes
# OUT/<stage>.txt (and OUT/<stage>.json for benchmarks); OUT/log.txt lists each stage's exit code and
# seconds. With TAR (a path outside OUT), the whole of OUT is also packed into that one file after
# every stage (for a machine that hands back only a few files; a run cut off keeps the stages done).
# OUT/clocks.csv samples the GPU's clocks, power and utilisation every 0.5 s meanwhile.
# SKIP="name ..." in the environment leaves those stages out (a second call for the later stages). Run plain
# `pytest` against an installed package (importlib import mode), not the source tree, when the
# tree is not installed editable.
set -u
OUT=${1:?usage: gpu_run.sh OUT [LIMIT_S [TAR]]}
LIMIT=${2:-600}
TAR=${3:-}
mkdir -p "$OUT"
T0=$(date +%s)
left() { echo $(( LIMIT - ($(date +%s) - T0) )); }
stage() {  # stage NAME SECONDS CMD...: at most SECONDS, and never past LIMIT
  local n=$1 s=$2 l a; shift 2
  case " ${SKIP:-} " in *" $n "*) echo "$n skipped: SKIP" >> "$OUT/log.txt"; return;; esac
  l=$(( $(left) - 5 )); [ "$s" -lt "$l" ] || s=$l
  if [ "$s" -le 5 ]; then echo "$n skipped: no time left" | tee -a "$OUT/log.txt"; return; fi
  a=$(date +%s); local from; from=$(date -u +%T)
  timeout "$s" "$@" > "$OUT/$n.txt" 2>&1
  echo "$n rc=$? in $(( $(date +%s) - a )) s (from $from UTC)" | tee -a "$OUT/log.txt"
  pack
}
pack() { [ -z "$TAR" ] || tar -czf "$TAR" -C "$(dirname "$OUT")" "$(basename "$OUT")"; }
bench() {  # bench NAME SECONDS PYTEST_ARGS...: a benchmark stage, its JSON in OUT/NAME.json
  local n=$1 s=$2; shift 2
  stage "$n" "$s" pytest -p no:cacheprovider "$@" --benchmark-json "$OUT/$n.json"
}
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$OUT/gpu.txt" 2>&1
for t in ncu nsys nvcc cuobjdump nvdisasm; do echo "$t: $(command -v $t || echo absent)"; done >> "$OUT/gpu.txt"  # profilers at hand
# the SM and memory clocks, power and utilisation every 0.5 s for the whole run (read only): the
# latency figures of short kernels depend on the clocks the GPU runs them at
nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.max.sm,clocks.mem,power.draw,utilization.gpu --format=csv -lms 500 > "$OUT/clocks.csv" 2>&1 &
CLOCKS=$!
trap 'kill $CLOCKS 2>/dev/null' EXIT
# the whole suite: 182-212 s on a fresh H100 machine (nineteenth session), most of it compiling
stage tests 260 pytest -n 16 -v -p no:cacheprovider tests
[ -f "$OUT/tests.txt" ] && { tail -3 "$OUT/tests.txt"; grep -E "^(FAILED|ERROR)" "$OUT/tests.txt" | head -30; }
bench ado 60 benchmarks/test_bench_ado.py -k cuda
bench semantics 40 benchmarks/test_bench_semantics.py -k "not cpu"
bench blocks 110 benchmarks/test_bench_models.py benchmarks/test_bench_mppi.py -k "cuda and block_shape"
stage profile 60 python3 scripts/profile_cycle.py --model all --device cuda:0 --out "$OUT/profile"
stage profile_floor 30 python3 scripts/profile_cycle.py --model m1 --samples 250 --horizon 10 --device cuda:0 --out "$OUT/profile-floor"
# Nsight Compute on one launch of each model's rollout and of the planner's critics and weights
# (where the machine has ncu and lets it read the counters): stall reasons, occupancy, throughput
ncu_stage() {  # ncu_stage NAME MODEL KERNEL_REGEX COUNT
  stage "$1" 45 ncu --kernel-name "regex:$3" --launch-skip 2 --launch-count "$4" --section SpeedOfLight \
    --section Occupancy --section LaunchStats --section WarpStateStats --section SchedulerStats --csv --page details \
    python3 scripts/profile_cycle.py --model "$2" --repeats 1 --device cuda:0 --out "$OUT/profile-ncu"
}
# the same per line of Python: source counters of one launch, compiled with line information,
# joined with nvdisasm's inlined line table of the cubin (scripts/ncu_lines.py; OUT/lines_*.md)
lines_stage() {  # lines_stage NAME MODEL KERNEL_REGEX
  stage "$1" 60 bash -c "ncu -f -o '$OUT/$1' --kernel-name 'regex:$3' --launch-skip 2 --launch-count 1 --section SourceCounters \
    --section WarpStateStats python3 scripts/profile_cycle.py --model $2 --repeats 1 --lineinfo --device cuda:0 --out '$OUT/profile-lines' \
    && ncu -i '$OUT/$1.ncu-rep' --page source --csv --print-source sass > '$OUT/$1-sass.csv' \
    && python3 scripts/ncu_lines.py --page '$OUT/$1-sass.csv' --out '$OUT/$1.md'; r=\$?; rm -f '$OUT/$1.ncu-rep'; exit \$r"
}
if command -v ncu > /dev/null; then
  ncu_stage ncu_m2 m2 m2_rollout_warp 1
  ncu_stage ncu_m3 m3 m3_rollout 1
  ncu_stage ncu_m1 m1 "m1_rollout|critics_kernel|softmax_weights|update_nominal|sample_controls" 5
  lines_stage lines_m2 m2 m2_rollout_warp
  lines_stage lines_m3 m3 m3_rollout
  lines_stage lines_critics m1 critics_kernel
else
  echo "ncu skipped: not on this machine" >> "$OUT/log.txt"
fi
stage profile_alt 50 python3 scripts/profile_cycle.py --model m2,m3 --impl m2=fused-tile --impl m3=tile --device cuda:0 --out "$OUT/profile"
bench models 100 benchmarks/test_bench_models.py benchmarks/test_bench_mppi.py -k "cuda and not block_shape"
bench pytorch_mppi 120 benchmarks/test_bench_pytorch_mppi.py -k cuda
stage scaling 300 python3 scripts/scaling.py --device cuda:0 --out "$OUT/scaling"
stage startup 120 python3 scripts/startup.py --device cuda:0 --out "$OUT/startup"
stage soak 600 python3 scripts/soak.py --model all --cycles 100000 --device cuda:0 --no-progress --out "$OUT/soak"
shopt -s nullglob
python3 benchmarks/summarise.py "$OUT"/*.json | tee "$OUT/summary.txt"
cat "$OUT/log.txt"
pack
