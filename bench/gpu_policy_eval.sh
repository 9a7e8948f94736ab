# Issue 10 on the GPU machine, right after bench/gpu_train.sh on the same warm machine (its
# runs are in $HOME/run-*): each run's last checkpoint on the 20 shipped starts x 3 with the
# paper's stop (0.9) and without (1.0), mujoco-warp + the policy on the GPU; then the best one
# by the 0.9 row mines 120 other starts (pusht-mine and 60 of seed 78) for the states where it
# got stuck or stopped short: those come back as $OUT/mined.npz, for virtual expert demos
# (`twind serve --start-from mined.npz` + `realissim-teleop --expert --from-starts`).
# Needs the staged wheels and .devassets.
nvidia-smi --query-gpu=name --format=csv,noheader
. bench/gpu_env.sh
backend=${EVAL_BACKEND:-mujoco-warp} device=${EVAL_DEVICE:-cuda} max_s=${MAX_S:-30}
runs=${RUNS_DIR:-$HOME}  # (the three overrides: a CPU smoke run of this script)
f() { grep -v "^Module\|^Warp\|^   "; }
ev() {  # name checkpoint stop [more twind eval args]
  local name=$1 ck=$2 stop=$3; shift 3
  timeout 150 python -m realissim.twind.cli eval --checkpoint "$ck" --repeats 3 --envs 60 \
    --backend "$backend" --device "$device" --max-sim-s "$max_s" --stop-progress "$stop" --out "$OUT/eval-$name" \
    --no-progress "$@" 2>&1 | f | tail -4
}
best= ; best_ok=-1
for run in "$runs"/run-*; do
  ck=$(ls "$run"/ckpt-*.pt | tail -1); n=$(basename "$run")
  echo "== $n $(basename "$ck")"
  ev "$n-0.9" "$ck" 0.9
  ev "$n-1.0" "$ck" 1.0
  ok=$(python -c "import json; r=json.load(open('$OUT/eval-$n-0.9/report.json')); \
print(r['policies'][0]['summary']['success']['k'])" 2>/dev/null || echo 0)
  echo "$n successes at 0.9: $ok"
  if [ "$ok" -gt "$best_ok" ]; then best=$ck; best_ok=$ok; fi
done
echo "best: $best ($best_ok)"
[ -n "$best" ] || exit 0
python - <<'PY'
import math

import numpy as np
import yaml

from realissim.clients.teleop.episodes import random_starts
from realissim.protocol.poses import yaw_from_quat
from realissim.twind.eval_cli import load_starts
from realissim.twind.scene import load_scene

g = load_scene("pusht").body("tblock").goal
goal = np.array([g.pos[0], g.pos[1], yaw_from_quat(g.quat)])
s = np.vstack([load_starts("pusht-mine"), random_starts(60, 78, goal)])
rows = [[float(x), float(y), math.degrees(yaw)] for x, y, yaw in s]
open("/tmp/mine120.starts", "w").write(yaml.safe_dump({"scene": "pusht", "starts": rows}))
print(len(rows), "mining starts")
PY
timeout 200 python -m realissim.twind.cli eval --checkpoint "$best" --starts /tmp/mine120.starts \
  --repeats 1 --seed 500 --envs 120 --backend "$backend" --device "$device" --max-sim-s "$max_s" --stop-progress 0.9 \
  --save-failures "$OUT/mined.npz" --save-short --out "$OUT/eval-mine" --no-progress 2>&1 | f | tail -4
python - "$best" <<'PY'
import os, pathlib, sys
from realissim.policy.cfm import deploy_copy
src = pathlib.Path(sys.argv[1])
out = deploy_copy(src, pathlib.Path(os.environ["OUT"]) / ("best-" + src.name))
print("best checkpoint (deploy copy) ->", out, out.stat().st_size // 1024, "KiB")
PY
