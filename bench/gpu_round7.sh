# Issue 9, second GPU call: the online tick after trimming the twin's host work, old vs new
# alternated (A B A B) in one call, the core's physics rows, the CUDA tests of the core.
nvidia-smi --query-gpu=name --format=csv,noheader
f() { grep -v "^Module\|^Warp\|^   "; }
online() {  # $1 tree, $2 tag
  (cd "$1" && RS_ROOT=$PWD . "$OLDPWD/bench/gpu_env.sh" && \
   python bench/bench_online.py --device cuda --backends mujoco --ticks 300 --out $OUT/online-$2.json 2>&1 | f | sed -n 2p)
}
ln -sfn "$PWD/.devassets" .baseline/.devassets
for i in 1 2 3; do online "$PWD" new$i; online "$PWD/.baseline" old$i; done
. bench/gpu_env.sh
python bench/bench_physics.py --device cuda --worlds 1,256,1024,4096 --ticks 200 --out $OUT/physics-new.json 2>&1 | f | tail -16
python -m pytest tests/test_correction_graph.py tests/test_core.py -q -x -p no:cacheprovider > $OUT/cuda-tests.txt 2>&1; tail -3 $OUT/cuda-tests.txt
