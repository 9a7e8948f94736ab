# Issue 10: train the state policy on the GPU machine (torch only: no wheels to stage).
# Carry the exported demos: `bench/bench_policy_lab.py --demos-dir D --virtual-demos V
# --export-demos .gputrain/demos_mixed.pkl` here, then in one call: `bash bench/gpu_train.sh`.
# What comes back: the logs, and the last two checkpoints of each run as deploy copies (EMA
# weights, no optimiser: they load for eval and the runner, and a run resumes from one with a
# fresh optimiser) with its loss.csv, in one tar split into 15 MB parts
# (`cat ckpts.tar.part-* | tar x`).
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
# the last two checkpoints of each run as deploy copies: whole ones are 20 MB each and a
# call brings back ~64 MB (the tenth session lost a tar part); deploy copies resume too
python - <<'PY'
import pathlib, shutil
from realissim.policy.cfm import deploy_copy
home = pathlib.Path.home()
for run in sorted(home.glob("run-*")):
    (home / "last" / run.name).mkdir(parents=True, exist_ok=True)
    for p in sorted(run.glob("ckpt-*.pt"))[-2:]:
        deploy_copy(p, home / "last" / run.name / p.name)
    if (run / "loss.csv").exists():
        shutil.copy(run / "loss.csv", home / "last" / run.name / "loss.csv")
PY
tar cf - -C "$HOME/last" . | split -b 15M - "$OUT/ckpts.tar.part-"
ls -la "$OUT"
