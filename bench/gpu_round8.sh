# Issue 11 on the GPU machine, one call: offline evaluation of a small state policy
# (bench/data/eval-ckpt, trained on the CPU by bench/make_eval_checkpoints.py), most important
# first: (a) 60 episodes x 30 s, mujoco-warp vs the C engine; (b) how many of the 60 end the
# same on both; (c) world-ticks/s with the policy at N = 20/256/1024/4096 + GPU memory;
# (d) a 20-checkpoint x 60-episode sweep sharing 1200 worlds. bench_eval.py rewrites
# $OUT/eval.json after every part, so a call cut short still brings back what finished.
# Needs the staged wheels (bench/README.md) and .devassets carried.
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
f() { grep -v "^Module\|^Warp\|^   "; }
. bench/gpu_env.sh
timeout 540 python bench/bench_eval.py --device cuda --out $OUT/eval.json 2>&1 | f | tail -30
