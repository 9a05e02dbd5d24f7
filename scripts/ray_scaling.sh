#!/usr/bin/env bash
cd "$(dirname "$0")/.." && exec "${FASA:-.venv/bin/fasa}" timing-costs ray-scaling "$@"  # moved to fasa.bench.ray_scaling
