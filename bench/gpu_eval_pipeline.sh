# Issue 11 in one call (wheels staged, .devassets carried): the eval loop with each tick
# launched before the host's bookkeeping of the last (EvalConfig.pipeline, the default on
# mujoco-warp) against the serial loop (--no-pipeline), alternated in one call: 4 096 worlds
# (part c), then 60 episodes x 30 s on 60 worlds (part a); JSON per row under $OUT.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
ev() {  # name parts bench_eval-args
  timeout "${EV_S:-150}" python bench/bench_eval.py --device cuda --parts "$2" --worlds 4096 \
    --engines mujoco-warp --out "$OUT/eval-$1.json" "${@:3}" 2>&1 \
    | grep -v "^Module\|^Warp\|^   " | tail -3
}
i=0
for r in ${ROWS:-pipe serial pipe serial}; do  # the first also compiles the kernels
  i=$((i + 1)); extra=""; [ "$r" = serial ] && extra=--no-pipeline
  echo "== c $i $r"; ev "c$i-$r" c $extra
done
[ -z "$SHORT" ] && for r in pipe serial; do
  extra=""; [ "$r" = serial ] && extra=--no-pipeline
  echo "== a $r"; ev "a-$r" a $extra
done
ls "$OUT"
