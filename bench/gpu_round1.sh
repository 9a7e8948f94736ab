# Issue 2 benchmarks on the GPU machine, one call: physics throughput and tick phases.
set -x
. bench/gpu_env.sh
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
python -c "import warp as wp; wp.init(); print(wp.get_cuda_devices())"
python bench/bench_physics.py --device cuda --worlds 1,256,1024,4096 --ticks 200 --out $OUT/physics.json 2>&1 | grep -v "^Module"
python bench/bench_tick.py --backends mujoco,mujoco-warp --device cuda --ticks 600 --out $OUT/tick.json 2>&1 | grep -v "^Module"
