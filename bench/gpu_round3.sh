# Issue 3 renderer benchmark against gsplat (JIT-built here with nvcc) on the same inputs.
. bench/gpu_env.sh
export TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=16
python bench/bench_render.py --device cuda --out $OUT/render.json 2>&1 | grep -v "^Module\|^Warp\|^   " | tail -40
