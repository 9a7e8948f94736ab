# Issue 15 (the pipelined correction) and issue 11 (where a batch tick goes) in one call,
# most important first (after staging the wheels; carry .devassets). The real daemon at
# --rate 240 with the lab's 3 x 480x270 at 60 fps (follower --fake): the refinement read in
# its own tick (the baseline) and one tick later (`--correction-pipelined`), alternated, at 1
# and 3 iterations; then 500 Hz pipelined; then bench/profile_tick.py. JSON per run under $OUT.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
f() { grep -v "^Module\|^Warp\|^   "; }
s=${SECONDS_EACH:-30}
lat() {  # name rate seconds twind-args [env]
  # PROBE=1: bench/host_jitter.py beside the row (its own process), from 30 s in (after the
  # daemon, lab and follower have started) for the row's seconds
  [ -n "$PROBE" ] && (sleep 30; python bench/host_jitter.py --seconds "$3" \
    --out "$OUT/jitter-$1.json" | tail -1) &
  timeout $(($3 + 90)) env $5 python bench/bench_latency.py --device cuda --rate "$2" --width 480 \
    --height 270 --seconds "$3" --lab-fps "${LAB_FPS:-60}" --lab-renderer warp --configs shm-corr \
    --twind-args="$4" --out "$OUT/lat-$1.json" 2>&1 | f | tail -5
  wait
}
declare -A args=([sync1]="--correction-iterations 1" [pipe1]="--correction-iterations 1 --correction-pipelined"
  [sync3]="--correction-iterations 3" [pipe3]="--correction-iterations 3 --correction-pipelined"
  [gil5]="--correction-iterations 1 --switch-interval-ms 5"
  [rt1]="--correction-iterations 1 --tick-cpus 3 --tick-priority 50"
  [omp1]="--correction-iterations 1")
# omp1 is sync1 with every process's OpenMP / BLAS pools at one thread (idle pool threads
# spin on the cores the tick needs)
declare -A envs=([omp1]="OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1")
# the host alone first: the probe's own floor
[ -n "$PROBE" ] && python bench/host_jitter.py --seconds 10 --out "$OUT/jitter-idle.json" | tail -1
# ROWS: which runs at 240 Hz, in order (the first also compiles the kernels); a run's name
# may repeat (alternation): "sync1 pipe1 sync3 pipe3 pipe1 sync1" by default; LAB_FPS: the
# lab cameras' rate (default 60: fewer frames say whether the overruns follow the lab's load);
# gil5 is sync1 with Python's own GIL switch interval (twind's default is 0.5 ms); rt1 is
# sync1 with the tick thread pinned to CPU 3 at SCHED_FIFO 50
i=0
for r in ${ROWS:-sync1 pipe1 sync3 pipe3 pipe1 sync1}; do
  i=$((i + 1)); echo "== $i $r"; lat "$i-$r" 240 "$s" "${args[$r]}" "${envs[$r]:-}"
done
[ -z "$SHORT" ] && lat 500-pipe1 500 20 "${args[pipe1]}"
[ -z "$NOPROFILE" ] && timeout 240 python bench/profile_tick.py --device cuda --worlds 20,4096 --ticks 20 \
  --out "$OUT/profile.json" 2>&1 | f | cut -c1-400
