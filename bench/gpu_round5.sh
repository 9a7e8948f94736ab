# The real daemon at 240 Hz with correction on the GPU: twind serve --device cuda
# --rate 240 + realissim-lab (real time, 3 x 480x270 at 30 fps, EGL) + follower --fake.
. bench/gpu_env.sh
export MUJOCO_GL=egl
nvidia-smi --query-gpu=name --format=csv,noheader
timeout 75 python bench/bench_latency.py --device cuda --rate 240 --width 480 --height 270 --seconds 10 \
  --configs shm-corr --out $OUT/latency240.json 2>&1 | grep -v "^Module\|^Warp\|^   "
for f in /tmp/lat*.log; do tail -c 3000 "$f" > $OUT/$(basename "$f"); done
