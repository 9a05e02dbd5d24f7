#!/usr/bin/env bash
# What `make lerobot` costs: wall time of building .venv-lerobot from nothing (downloads, or pip's cache
# where it has them: say which in the result) and its size on disk, into results/lerobot/install.json.
#   bash scripts/lerobot_install_cost.sh [cold|warm-cache]
set -euo pipefail
cd "$(dirname "$0")/.."
cache=${1:-warm-cache}
rm -rf .venv-lerobot
start=$(date +%s)
make lerobot > /dev/null
seconds=$(( $(date +%s) - start ))
bytes=$(du -sb .venv-lerobot | cut -f1)
torch=$(.venv-lerobot/bin/python -c "import torch; print(torch.__version__)")
mkdir -p results/lerobot
printf '{"build_seconds": %s, "venv_bytes": %s, "torch": "%s", "pip_cache": "%s"}\n' \
  "$seconds" "$bytes" "$torch" "$cache" > results/lerobot/install.json
cat results/lerobot/install.json
