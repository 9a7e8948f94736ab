# Issue 10: train the state policy on the GPU machine (torch only: no wheels to stage).
# Carry the exported demos: `bench/bench_policy_lab.py --demos-dir D --virtual-demos V
# --export-demos .gputrain/demos_mixed.pkl` here, then in one call: `bash bench/gpu_train.sh`.
# What comes back: the logs, and the last two checkpoints of each run as deploy copies (EMA
# weights, no optimiser: they load for eval and the runner, and a run resumes from one with a
# fresh optimiser) with its loss.csv, in one tar split into 15 MB parts
# (`cat ckpts.tar.part-* | tar x`).
# SPEED=1 first runs the graphed-training tests and bench/bench_train.py (eager against
# CUDA-graph steps, ~2 min). EVAL_SEEDS="0 500" (needs the wheels staged: twind eval on
# mujoco-warp) sweeps each run's last EVAL_LAST (default 4) checkpoints on the GPU after
# training (20 starts x 3 per seed, EVAL_S s in all) and brings back the KEEP (default 2) best
# by pooled success instead of the last, with sweep-<run>.json.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
if [ -n "$SPEED" ]; then
  timeout 120 python -m pytest -q -p no:cacheprovider --noconftest tests/test_train_graphs.py \
    2>&1 | tail -3
  (cd bench && timeout 240 python bench_train.py --device cuda --steps ${SPEED_STEPS:-400} \
    --out "$OUT/train-speed.json" 2>&1 | tail -6)
fi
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
  # DEMOS_<name>: this run's demos (default DEMOS)
  local own="DEMOS_$1"
  timeout "$cap" python bench/bench_policy_lab.py --train-demos "${!own:-$demos}" --out "$HOME/run-$1" \
    --steps "$steps" --device cuda --config-json "$2" > "$OUT/train-$1.log" 2>&1
}
# side by side on the one GPU: RUNS="name=config-json;name=config-json" (default: the
# default net and a wider one)
runs=${RUNS:-'default={"goal_hold": 0.15};medium={"goal_hold": 0.15, "channels": [128, 256], "cond_dim": 256}'}
IFS=';' read -ra specs <<< "$runs"
for spec in "${specs[@]}"; do run "${spec%%=*}" "${spec#*=}" & done
wait
tail -c 400 "$OUT"/train-*.log
# EVAL_S (default 150) caps the whole sweep: the tarball must still be made inside the
# call's 600 s (the eighteenth session's first sweep ran past it and brought nothing back)
timeout "${EVAL_S:-150}" bash -c '
for seed in $EVAL_SEEDS; do
  for run in "$HOME"/run-*; do
    cks=$(ls "$run"/ckpt-*.pt | tail -n "${EVAL_LAST:-4}")
    python -m realissim.twind.cli eval --backend mujoco-warp --device cuda \
      --envs $((60 * $(echo "$cks" | wc -l))) --no-progress --repeats 3 --stop-progress 0.9 \
      --seed "$seed" $(for c in $cks; do echo --checkpoint "$c"; done) \
      --out "$HOME/evals/$(basename "$run")-s$seed" 2>&1 | grep -v "^Warp\|^Module" | tail -2
  done
done'
# deploy copies (whole checkpoints are 4x larger and a call brings back ~64 MB: the tenth
# session lost a tar part; deploy copies resume too) of the KEEP best by the sweep, or the last;
# one file per run's sweep (a call brings back a limited number of files)
KEEP=${KEEP:-2} python - <<'PY'
import json, os, pathlib, shutil
from realissim.policy.cfm import deploy_copy
home, out = pathlib.Path.home(), pathlib.Path(os.environ["OUT"])
keep = int(os.environ["KEEP"])
for run in sorted(home.glob("run-*")):
    (home / "last" / run.name).mkdir(parents=True, exist_ok=True)
    wins: dict[str, list[int]] = {}
    for rep in (home / "evals").glob(f"{run.name}-s*/report.json"):
        for pol in json.loads(rep.read_text())["policies"]:
            s = pol["summary"]["success"]
            w = wins.setdefault(pathlib.Path(pol["label"]).name, [0, 0])
            w[0], w[1] = w[0] + s["k"], w[1] + s["n"]
    for name, (k, n) in sorted(wins.items()):
        print(f"{run.name} {name}: {k}/{n} = {k / n:.1%}")
    (out / f"sweep-{run.name}.json").write_text(json.dumps(wins, indent=1))
    ranked = sorted(wins, key=lambda c: -wins[c][0] / wins[c][1])
    pick = ranked[:keep] if ranked else [p.name for p in sorted(run.glob("ckpt-*.pt"))[-keep:]]
    for name in pick:
        deploy_copy(run / name, home / "last" / run.name / name)
    if (run / "loss.csv").exists():
        shutil.copy(run / "loss.csv", home / "last" / run.name / "loss.csv")
PY
tar cf - -C "$HOME/last" . | split -b 15M - "$OUT/ckpts.tar.part-"
ls -la "$OUT"
