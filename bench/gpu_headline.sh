# Issue 15's numbers in one call, most important first (after staging the wheels; carry
# .devassets): the real daemon through Zenoh at --rate 240 for 60 s with the lab on
# mujoco-warp's renderer (3 x 480x270 at 60 fps, follower --fake); the in-process corrected
# tick on the reference refinement path vs the culled/fused one (item 4), alternated; then
# the daemon at 500 and 60 Hz. JSON per run under $OUT.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
f() { grep -v "^Module\|^Warp\|^   "; }
lat() {
  timeout $(($2 + $3)) python bench/bench_latency.py --device cuda --rate "$1" --width 480 \
    --height 270 --seconds "$2" --lab-fps 60 --lab-renderer warp --configs shm-corr \
    --out "$OUT/online-$1.json" 2>&1 | f | tail -4
}
lat 240 60 120  # the first run also compiles the kernels
timeout 130 python bench/bench_online.py --device cuda --backends mujoco --ticks 200 \
  --paths old,new,old,new --out $OUT/online-paths.json 2>&1 | f | tail -12
# the other rates when there is time: SHORT=1 skips them
if [ -z "$SHORT" ]; then lat 500 20 60; lat 60 20 60; fi
for l in /tmp/lat*.log; do [ -f "$l" ] && tail -c 3000 "$l" > "$OUT/$(basename "$l")"; done
