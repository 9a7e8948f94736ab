# Issue 2/3 benchmarks on the GPU machine: CUDA checks of the rasterizer, the online tick, tick phases.
. bench/gpu_env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -m pytest tests/test_rasterizer.py -q -x -p no:cacheprovider 2>&1 | tail -5
python bench/bench_online.py --device cuda --backends mujoco,mujoco-warp --ticks 300 --out $OUT/online.json 2>&1 | grep -v "^Module\|^Warp\|^   "
python bench/bench_tick.py --backends mujoco,mujoco-warp --device cuda --ticks 600 --out $OUT/tick.json 2>&1 | grep -v "^Module\|^Warp\|^   "
