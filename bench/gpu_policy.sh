# Issue 10's policy benchmark on the GPU machine in one call, no wheels to stage (torch only):
# inference latency per chunk for each representation and integration step count, training
# steps/s; the same on the machine's CPU cores in the same call as the baseline.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
timeout 200 python bench/bench_policy.py --device cuda --reprs state,wrist,static,real \
  --out "$OUT/policy-cuda.json" 2>&1 | tail -14
timeout 150 python bench/bench_policy.py --device cpu --reprs state,wrist --reps 10 \
  --train-steps 20 --out "$OUT/policy-cpu.json" 2>&1 | tail -8
