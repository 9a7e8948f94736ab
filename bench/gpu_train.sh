# Issue 10: train the state policy on the GPU machine (torch only: no wheels to stage).
# Carry the exported dataset: `bench/bench_policy_lab.py --demos-dir D --export-dataset
# .gputrain/demos30.npz` here, then in one call: `bash bench/gpu_train.sh` (checkpoints under $OUT).
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
npz=${NPZ:-.gputrain/demos30.npz}
steps=${STEPS:-20000}
# the default net and a wider one, side by side on the one GPU
# a time cap per run (TRAIN_S) keeps the call inside the session's device budget: the
# checkpoints written by then (every steps/10) come back under $OUT
cap=${TRAIN_S:-600}
timeout "$cap" python bench/bench_policy_lab.py --train-npz "$npz" --out "$OUT/run-default" --steps "$steps" \
  --device cuda > "$OUT/train-default.log" 2>&1 &
timeout "$cap" python bench/bench_policy_lab.py --train-npz "$npz" --out "$OUT/run-wide" --steps "$steps" \
  --device cuda --config-json '{"channels": [128, 256, 512], "cond_dim": 256}' \
  > "$OUT/train-wide.log" 2>&1 &
wait
tail -c 300 "$OUT"/train-*.log
timeout "${BENCH_S:-120}" python bench/bench_policy.py --device cuda --out "$OUT/policy-cuda.json" 2>&1 | tail -20 || true
