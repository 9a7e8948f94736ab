# Issue 15 items 1-2 on the GPU machine (it has no OpenGL): `twind demo --device cuda` first
# (lab, twin, follower and expert in real time at 480x270, 3 cameras at 60 fps), then the lab's
# mujoco-warp renderer alone. Stage the wheels first (bench/README.md, with pin-pink and its
# QP solver for the expert), then in the call that runs, carry .devassets and the last wheel
# folder:   bash .whl/c7/stage.sh && export PYTHONPATH=$HOME/site && bash bench/gpu_lab.sh
# (results under $OUT). DEMO_S: the demo's twin seconds (default 60).
nvidia-smi --query-gpu=name --format=csv,noheader
git rev-parse --short HEAD 2>/dev/null
. bench/gpu_env.sh
f() { grep -v "^Module\|^Warp\|^   "; }
timeout $((${DEMO_S:-60} + 180)) python -m realissim.clients.demo --device cuda \
  --duration "${DEMO_S:-60}" --port 7463 > $OUT/demo-cuda.txt 2>&1
echo "demo exit $?"; f < $OUT/demo-cuda.txt | tail -16
d=$(sed -n 's/^realissim demo: logs in \([^;]*\);.*/\1/p' $OUT/demo-cuda.txt)
[ -n "$d" ] && mkdir -p $OUT/demo-logs && cp "$d"/*.log $OUT/demo-logs/ 2>/dev/null
[ -n "$DEMO_ONLY" ] && exit 0
# frames/s per camera, 3 cameras; the OpenGL rows say why OpenGL cannot start there
python bench/bench_lab.py --device cuda --renderers opengl,warp --sizes 480x270,240x135 \
  --iters 50 --steps 1000 --out $OUT/lab-cuda.json 2>&1 | f
python bench/bench_lab.py --device cuda --renderers warp --supersample 2 --sizes 480x270 \
  --iters 50 --steps 0 --out $OUT/lab-cuda-ss2.json 2>&1 | f | tail -5
timeout 90 python -m realissim.clients.lab.main --listen tcp/127.0.0.1:7461 --renderer warp \
  --render-device cuda --fps 90 --duration 10 > $OUT/lab-realtime.txt 2>&1
echo "lab exit $?"; f < $OUT/lab-realtime.txt | tail -4
