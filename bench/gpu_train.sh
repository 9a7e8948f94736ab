# Issue 10: train the state policy on the GPU machine (torch only: no wheels to stage).
# Carry the exported demos: `bench/bench_policy_lab.py --demos-dir D --virtual-demos V
# --export-demos .gputrain/demos_mixed.pkl` here, then in one call: `bash bench/gpu_train.sh`.
# What comes back: the logs, and the last two checkpoints of each run (whole: they resume)
# and its loss.csv in one tar split into 15 MB parts (`cat ckpts.tar.part-* | tar x`).
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
demos=${DEMOS:-.gputrain/demos_mixed.pkl}
steps=${STEPS:-60000}
# a time cap per run (TRAIN_S) keeps the call inside the session's device budget: the
# checkpoints written by then (every steps/10) are what comes back
cap=${TRAIN_S:-500}
run() {
  # .gputrain/init-<name>.pt (a checkpoint of the same config): the run continues from it
  [ -f ".gputrain/init-$1.pt" ] && mkdir -p "$HOME/run-$1" && cp ".gputrain/init-$1.pt" \
    "$HOME/run-$1/$(python -c "import torch; print('ckpt-%07d.pt' % torch.load( \
      '.gputrain/init-$1.pt', map_location='cpu', weights_only=True)['step'])")"
  timeout "$cap" python bench/bench_policy_lab.py --train-demos "$demos" --out "$HOME/run-$1" \
    --steps "$steps" --device cuda --config-json "$2" > "$OUT/train-$1.log" 2>&1
}
# side by side on the one GPU: RUNS="name=config-json;name=config-json" (default: the
# default net and a wider one)
runs=${RUNS:-'default={"goal_hold": 0.15};medium={"goal_hold": 0.15, "channels": [128, 256], "cond_dim": 256}'}
IFS=';' read -ra specs <<< "$runs"
for spec in "${specs[@]}"; do run "${spec%%=*}" "${spec#*=}" & done
wait
tail -c 400 "$OUT"/train-*.log
mkdir -p "$HOME/last"
for run in "$HOME"/run-*; do  # the last two checkpoints of each run, whole (they resume)
  mkdir -p "$HOME/last/$(basename "$run")"
  cp $(ls "$run"/ckpt-*.pt | tail -2) "$run/loss.csv" "$HOME/last/$(basename "$run")/"
done
tar cf - -C "$HOME/last" . | split -b 15M - "$OUT/ckpts.tar.part-"
ls -la "$OUT"
