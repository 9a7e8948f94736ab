# Issue 15 (the pipelined correction) and issue 11 (where a batch tick goes) in one call,
# most important first (after staging the wheels; carry .devassets). The real daemon at
# --rate 240 with the lab's 3 x 480x270 at 60 fps (follower --fake): the refinement read in
# its own tick (the baseline) and one tick later (`--correction-pipelined`), alternated, at 1
# and 3 iterations; then 500 Hz pipelined; then bench/profile_tick.py. JSON per run under $OUT.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
f() { grep -v "^Module\|^Warp\|^   "; }
s=${SECONDS_EACH:-30}
lat() {  # name rate seconds twind-args
  timeout $(($3 + 90)) python bench/bench_latency.py --device cuda --rate "$2" --width 480 \
    --height 270 --seconds "$3" --lab-fps 60 --lab-renderer warp --configs shm-corr \
    --twind-args="$4" --out "$OUT/lat-$1.json" 2>&1 | f | tail -3
}
lat it1-sync 240 "$s" "--correction-iterations 1"  # the first run also compiles the kernels
lat it1-pipe 240 "$s" "--correction-iterations 1 --correction-pipelined"
lat it3-sync 240 "$s" "--correction-iterations 3"
lat it3-pipe 240 "$s" "--correction-iterations 3 --correction-pipelined"
lat it1-pipe-b 240 "$s" "--correction-iterations 1 --correction-pipelined"
lat it1-sync-b 240 "$s" "--correction-iterations 1"
[ -z "$SHORT" ] && lat 500-pipe 500 20 "--correction-iterations 1 --correction-pipelined"
timeout 240 python bench/profile_tick.py --device cuda --worlds 20,4096 --ticks 20 \
  --out "$OUT/profile.json" 2>&1 | f | cut -c1-400
