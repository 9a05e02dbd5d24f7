#!/usr/bin/env bash
# moved to `fasa timing-costs ray-scaling` (fasa.bench.ray_scaling); OUT (the old results folder) still sets the file
cd "$(dirname "$0")/.." && exec "${FASA:-.venv/bin/fasa}" timing-costs ray-scaling ${OUT:+--out "$OUT/scaling.json"} "$@"
