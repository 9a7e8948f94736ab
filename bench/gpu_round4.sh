# The online tick with the graph-captured correction, and the correction's CUDA tests.
# Most important first: a call cut short still brings the main numbers back.
. bench/gpu_env.sh
nvidia-smi --query-gpu=name --format=csv,noheader
f() { grep -v "^Module\|^Warp\|^   "; }
python bench/bench_online.py --device cuda --backends mujoco --ticks 300 --out $OUT/online.json 2>&1 | f
python bench/bench_online.py --device cuda --backends mujoco --ticks 300 --move-robot --out $OUT/online_move.json 2>&1 | f | tail -4
python -m pytest tests/test_correction_graph.py -q -x -p no:cacheprovider > $OUT/cg.txt 2>&1; tail -3 $OUT/cg.txt
python bench/profile_correction.py --device cuda --out $OUT/profile.txt 2>&1 | f | head -30
python bench/bench_online.py --device cuda --backends mujoco --ticks 300 --iterations 1 --out $OUT/online1.json 2>&1 | f | tail -4
python -m pytest tests/test_rasterizer.py -q -x -p no:cacheprovider 2>&1 | tail -3
