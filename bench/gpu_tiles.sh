# Issue 15 item 4 on the GPU, one call: the corrected tick on the reference refinement path
# ("old") against tile culling + fused loss + batched memsets ("new"), alternated in the same
# process so both see the same card and clocks; then the per-kernel profile of both and the
# paths' CUDA equivalence tests. Most important first: a call cut short still brings the
# main numbers back. Needs the staged wheels (warp-lang, mujoco suffice) and .devassets.
. bench/gpu_env.sh
nvidia-smi --query-gpu=name --format=csv,noheader
f() { grep -v "^Module\|^Warp\|^   "; }
python bench/bench_online.py --device cuda --backends mujoco --ticks 300 --paths old,new,old,new --out $OUT/online-paths.json 2>&1 | f
python bench/profile_correction.py --device cuda --paths old,new --out $OUT/profile-paths.txt 2>&1 | f | tail -3
python -m pytest tests/test_correction_paths.py tests/test_correction_graph.py -q -x -p no:cacheprovider > $OUT/paths.txt 2>&1; tail -3 $OUT/paths.txt
python bench/bench_online.py --device cuda --backends mujoco --ticks 300 --move-robot --paths old,new --out $OUT/online-paths-move.json 2>&1 | f
python bench/profile_correction.py --device cuda --paths cull,fuse,zero --out $OUT/profile-features.txt 2>&1 | f | tail -3
