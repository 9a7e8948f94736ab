# Issue 15 item 1: the lab's mujoco-warp renderer on the GPU machine (it has no OpenGL).
# Stage the wheels first (bench/README.md: warp-lang, mujoco, mujoco-warp, eclipse-zenoh, pyopengl,
# ...), then in the call that runs, carry .devassets and the last wheel folder:
#   bash .whl/c4/stage.sh && bash bench/gpu_lab.sh          (results under $OUT)
nvidia-smi --query-gpu=name --format=csv,noheader
git rev-parse --short HEAD 2>/dev/null
. bench/gpu_env.sh
f() { grep -v "^Module\|^Warp\|^   "; }
# frames/s per camera, 3 cameras; the OpenGL rows say why OpenGL cannot start there
python bench/bench_lab.py --device cuda --renderers opengl,warp --sizes 480x270,240x135 \
  --iters 50 --steps 1000 --out $OUT/lab-cuda.json 2>&1 | f
python bench/bench_lab.py --device cuda --renderers warp --supersample 2 --sizes 480x270 \
  --iters 50 --steps 0 --out $OUT/lab-cuda-ss2.json 2>&1 | f | tail -5
# the lab itself in real time with the warp renderer: 3 cameras, 480x270, 90 fps, 10 s
timeout 90 python -m realissim.clients.lab.main --listen tcp/127.0.0.1:7461 --renderer warp \
  --render-device cuda --fps 90 --duration 10 > $OUT/lab-realtime.txt 2>&1
echo "lab exit $?"; grep -v "^Module\|^Warp\|^   " $OUT/lab-realtime.txt | tail -4
# issue 15 item 2: the whole online loop in real time (twin on cuda, lab on warp, follower,
# expert), 60 s of twin time; the demo's last lines hold the twin-vs-lab block error
timeout 240 python -m realissim.clients.demo --device cuda --duration 60 --port 7463 \
  > $OUT/demo-cuda.txt 2>&1
echo "demo exit $?"; tail -6 $OUT/demo-cuda.txt
d=$(sed -n 's/^realissim demo: logs in \([^;]*\);.*/\1/p' $OUT/demo-cuda.txt)
[ -n "$d" ] && mkdir -p $OUT/demo-logs && cp "$d"/*.log $OUT/demo-logs/ 2>/dev/null
