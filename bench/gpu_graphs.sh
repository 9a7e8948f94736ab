# The policy's CUDA-graph flow in the offline evaluator (after the wheels are staged):
# bench_eval part a (60 episodes, 60 worlds, mujoco-warp, the policy on the GPU), the flow
# replayed as a graph vs eager (the baseline), alternated in one call; then the per-kernel
# profile of a batch tick (bench/profile_tick.py) if time is left.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
f() { grep -v "^Module\|^Warp\|^   "; }
for m in graph eager graph; do
  x=""; [ $m = eager ] && x=--no-cuda-graphs
  timeout 150 python bench/bench_eval.py --device cuda --parts a --engines mujoco-warp $x \
    --out "$OUT/eval-a-$m-$RANDOM.json" 2>&1 | f | grep "^a " | sed "s/^/$m /"
done
timeout ${PROFILE_S:-150} python bench/profile_tick.py --device cuda --worlds 20,4096 --ticks 20 \
  --out "$OUT/profile.json" 2>&1 | f | cut -c1-400
