# Issues 11 and 15 in one call, most important first, each a ratio against a baseline run in
# the same call (after staging the wheels; carry .devassets). The baseline tree sits at
# .baseline (not ignored, so it travels; not committed):
#   rm -rf .baseline && mkdir .baseline && git archive <commit> twind protocol clients policy \
#     | tar x -C .baseline
# 1. bench_eval.py parts d (20 checkpoints x 60 episodes sharing 1 200 worlds) and c (4 096
#    worlds), the baseline's product code, then this checkout's (the bench script is this one);
#    then c with chunks a tick late, the decision overlapping the step and not
# 2. the daemon at 240 Hz with the lab's 3 x 480x270 (gpu_pipeline.sh rows): Python's own GIL
#    switch interval (5 ms) against twind's default 0.5 ms, alternated
# 3. profile_tick.py part 5 (the eval loop under cProfile) at 4 096 worlds, this checkout
nvidia-smi --query-gpu=name --format=csv,noheader
f() { grep -v "^Module\|^Warp\|^   "; }
ev() {  # name tree parts [bench_eval args]
  (RS_ROOT=$2 . bench/gpu_env.sh && timeout 200 python bench/bench_eval.py --device cuda \
    --parts "$3" --worlds 4096 --engines mujoco-warp --out "$OUT/eval-$1.json" "${@:4}" 2>&1 \
    | f | tail -4)
}
[ -d .baseline/twind ] && ev base "$PWD/.baseline" dc
ev new "$PWD" dc
# chunks a tick late (the runner's latency): the policy decides while the device steps, and
# the same with the decision first (the baseline of that overlap)
ev late "$PWD" c --latency-ms 17
ev late-serial "$PWD" c --latency-ms 17 --no-overlap
ROWS=${ROWS:-"gil5 sync1 gil5 sync1"} SECONDS_EACH=${SECONDS_EACH:-40} SHORT=1 NOPROFILE=1 \
  bash bench/gpu_pipeline.sh
. bench/gpu_env.sh
timeout 150 python bench/profile_tick.py --device cuda --worlds 4096 --parts 5 \
  --out "$OUT/profile5.json" 2>&1 | f | cut -c1-300 | tail -30
