#!/usr/bin/env bash
# Ray backend on 1 and then 2 CPUs of this machine: the same 20 paired PickCube-v1 episodes (baseline and
# fasa, DDIM K = 8), wall time of each run into results/ray/scaling.json. Run it on an otherwise idle
# machine: it measures scaling, so other jobs on the cores make it meaningless. The committed figure,
# legacy/results/ray/scaling.json, ran on the first-recipe U-Net (legacy/checkpoints/PickCube-v1).
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=${FASA:-.venv/bin/fasa}
OUT=${OUT:-results/ray}
rm -rf "$OUT/runs"; mkdir -p "$OUT/runs"
trap 'rm -rf "$OUT/runs"' EXIT  # only the timing is kept
for workers in 1 2; do
  start=$(date +%s.%N)
  $FASA eval --task PickCube-v1 --policy checkpoints/PickCube-v1 --sampler ddim --base-steps 8 --episodes 10 \
    --modes baseline fasa --backend ray --workers "$workers" --out "$OUT/runs/workers-$workers" > /dev/null 2>&1
  echo "$workers $(echo "$(date +%s.%N) - $start" | bc)"
done | .venv/bin/python -c "
import json, os, sys
rows = {f'{w}_cpu': {'wall_s': round(float(s), 1)} for w, s in (line.split() for line in sys.stdin)}
rows['ratio_1_over_2'] = round(rows['1_cpu']['wall_s'] / rows['2_cpu']['wall_s'], 2)
rows['load_average_after'] = os.getloadavg()
from fasa.io import write_json_atomic
write_json_atomic('$OUT/scaling.json', rows); print(json.dumps(rows))"
