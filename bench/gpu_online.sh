# Issue 15's benchmark on the GPU machine, one call after staging the wheels (bench/README.md;
# carry .devassets): the real daemon through Zenoh, twind serve --device cuda with correction,
# realissim-lab in real time on mujoco-warp's renderer (no OpenGL there), 3 cameras at
# 480x270 and 60 fps, follower --fake at 1 kHz; --rate 240 first (the target: 0 overruns over
# 60 s, capture -> corrected state p99 < 10 ms), then 500 and 60. JSON per rate under $OUT.
nvidia-smi --query-gpu=name --format=csv,noheader
git rev-parse --short HEAD 2>/dev/null
. bench/gpu_env.sh
f() { grep -v "^Module\|^Warp\|^   "; }
for spec in 240:60 500:20 60:20; do
  rate=${spec%%:*}; secs=${spec##*:}
  timeout $((secs + 90)) python bench/bench_latency.py --device cuda --rate "$rate" --width 480 \
    --height 270 --seconds "$secs" --lab-fps 60 --lab-renderer warp --configs shm-corr \
    --out "$OUT/online-$rate.json" 2>&1 | f | tail -4
done
for l in /tmp/lat*.log; do [ -f "$l" ] && tail -c 3000 "$l" > "$OUT/$(basename "$l")"; done
