# Issue 15 item 3 on the GPU machine: renders on the worker (own CUDA context) vs in the
# tick, and frame ingest (rgb8, JPEG) beside the corrected tick, at 240 and 500 Hz; whether
# the worker's own context draws what the shared device draws (printed by the bench).
# Run from the checkout after staging the wheels (bench/README.md).
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
f() { grep -v "^Module\|^Warp\|^   "; }
python bench/bench_render_worker.py --device cuda --rate 240 --seconds 10 --correction \
  --out $OUT/render-worker-240.json 2>&1 | f | tail -12
python bench/bench_render_worker.py --device cuda --rate 500 --seconds 6 --correction \
  --cases bare,inline,worker,decode-jpeg,worker+jpeg --out $OUT/render-worker-500.json 2>&1 | f | tail -8
