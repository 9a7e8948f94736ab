# Issue 10's policy benchmark on the GPU machine in one call, no wheels to stage (torch only):
# the CUDA-graph tests, then inference latency per chunk for each representation and
# integration step count (graph-replayed and eager, alternated), at batch 1 (the runner) and
# 60 (a 60-world eval), training steps/s; the same on the machine's CPU cores as the baseline.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
timeout 120 python -m pytest -q -p no:cacheprovider --noconftest tests/test_policy_graphs.py 2>&1 | tail -3
timeout 200 python bench/bench_policy.py --device cuda --reprs state,wrist --reps 50 \
  --out "$OUT/policy-cuda.json" 2>&1 | tail -6
timeout 120 python bench/bench_policy.py --device cuda --reprs state,wrist --reps 30 \
  --infer-batch 60 --train-steps 5 --out "$OUT/policy-cuda-b60.json" 2>&1 | tail -6
timeout 150 python bench/bench_policy.py --device cpu --reprs state --reps 10 \
  --train-steps 20 --out "$OUT/policy-cpu.json" 2>&1 | tail -5
