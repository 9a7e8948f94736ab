# Issue 9 on the GPU machine, one call: the online tick and the physics throughput of
# the batched core, side by side with the same benchmarks of the tree before it
# (a5cd6c3, exported to .baseline/ by `git archive`), then the correction's CUDA tests.
# Most important first: a call cut short still brings the main numbers back.
nvidia-smi --query-gpu=name --format=csv,noheader
f() { grep -v "^Module\|^Warp\|^   "; }
online() {  # $1 tree, $2 tag
  (cd "$1" && RS_ROOT=$PWD . "$OLDPWD/bench/gpu_env.sh" && \
   python bench/bench_online.py --device cuda --backends mujoco --ticks 300 --out $OUT/online-$2.json 2>&1 | f | tail -6)
}
physics() {
  (cd "$1" && RS_ROOT=$PWD . "$OLDPWD/bench/gpu_env.sh" && \
   python bench/bench_physics.py --device cuda --worlds 1,256,1024,4096 --ticks 200 --out $OUT/physics-$2.json 2>&1 | f | tail -16)
}
ln -sfn "$PWD/.devassets" .baseline/.devassets
online "$PWD" new; online "$PWD/.baseline" old
online "$PWD" new2; online "$PWD/.baseline" old2
physics "$PWD" new; physics "$PWD/.baseline" old
. bench/gpu_env.sh
python -m pytest tests/test_correction_graph.py tests/test_core.py -q -x -p no:cacheprovider > $OUT/cuda-tests.txt 2>&1; tail -3 $OUT/cuda-tests.txt
# Offline evaluation throughput (issue 11): a hold-still policy, 1024 worlds, GPU vs C engine
. bench/gpu_env.sh
for be in "mujoco-warp --device cuda" "mujoco"; do
  python -m realissim.twind.cli eval --policy hold --backend $be --envs 1024 --repeats 52 \
    --max-sim-s 5 --no-progress --out $OUT/eval-${be%% *} 2>&1 | f | tail -3
done
