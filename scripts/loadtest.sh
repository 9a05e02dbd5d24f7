#!/usr/bin/env bash
# The load-test sweep behind results/serve/: `fasa serve` with the shipped PickCube-v1 policy (DDIM,
# K = 16) under each configuration, `fasa loadtest` at 1, 2, 4, 8 and 16 simulated robots against it,
# then the summary table and plot (results/serve/summary.md, summary.json, latency_p95.png).
#
#   bash scripts/loadtest.sh
#
# Configurations: the fixed-K baseline, FASA (fasa, fasa-plus) and a static schedule (static-8), each
# with batching on (--max-batch 32) and off (--max-batch 1). A robot asks for a chunk every
# act_horizon = 8 control steps at 20 Hz, 2.5 requests per second (RATE). Run it on an otherwise idle
# machine: the latencies are the point. Every variable below can be set from the environment, e.g. a
# smoke run: OUT=/tmp/serve-smoke MODES=fasa BATCHES=32 CLIENTS=2 DURATION=3 bash scripts/loadtest.sh
# ENGINES="traced onnxruntime" runs each configuration under each denoiser engine (`fasa serve --engine`); a
# configuration under another engine than traced is labelled MODE-batchN-ENGINE.
set -euo pipefail
cd "$(dirname "$0")/.."
FASA=${FASA:-.venv/bin/fasa}
PYTHON=${PYTHON:-.venv/bin/python}
POLICY=${POLICY:-checkpoints/PickCube-v1}
MODES=${MODES:-"baseline fasa fasa-plus static-8"}
BATCHES=${BATCHES:-"32 1"}
CLIENTS=${CLIENTS:-"1 2 4 8 16"}
DURATION=${DURATION:-30}
WARMUP=${WARMUP:-3}
RATE=${RATE:-2.5}
THREADS=${THREADS:-2}
BUDGET_MS=${BUDGET_MS:-200}
PORT=${PORT:-8765}
OUT=${OUT:-results/serve}
ENGINES=${ENGINES:-traced}

wait_healthy() {
  for _ in $(seq 1 600); do
    if "$PYTHON" -c "import urllib.request,sys; urllib.request.urlopen('http://127.0.0.1:$PORT/healthz', timeout=1)" \
      2>/dev/null; then return 0; fi
    kill -0 "$1" 2>/dev/null || { echo "fasa serve exited before it was ready" >&2; return 1; }
    sleep 0.5
  done
  echo "fasa serve did not become ready" >&2
  return 1
}

for mode in $MODES; do
  for batch in $BATCHES; do
   for engine in $ENGINES; do
    label="$mode-batch$batch"
    [ "$engine" = traced ] || label="$label-$engine"
    mkdir -p "$OUT/$label"
    "$FASA" serve --policy "$POLICY" --sampler ddim --base-steps 16 --mode "$mode" --max-batch "$batch" \
      --threads "$THREADS" --port "$PORT" --engine "$engine" > "$OUT/$label/serve.log" 2>&1 &
    server=$!
    trap 'kill $server 2>/dev/null || true' EXIT
    wait_healthy "$server"
    for n in $CLIENTS; do
      "$FASA" loadtest --url "ws://127.0.0.1:$PORT" --clients "$n" --duration "$DURATION" --warmup "$WARMUP" \
        --rate "$RATE" --label "$label" --out "$OUT/$label/clients-$n.json"
    done
    kill "$server"
    wait "$server" 2>/dev/null || true
    trap - EXIT
    rm -f "$OUT/$label/serve.log"
   done
  done
done
"$PYTHON" -c "import sys; from fasa.serve.loadtest import summarize_results; summarize_results(sys.argv[1], float(sys.argv[2]))" \
  "$OUT" "$BUDGET_MS"
cat "$OUT/summary.md"
