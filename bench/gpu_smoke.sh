#!/usr/bin/env bash
# GPU smoke test at paper scale (issue 27): STDiT3-XL/2 bf16 training step with checkpointing (peak
# memory, step time), planner sampling at 50 vs 10 RF steps (Table 6), policy latency (Table 7).
# Random weights, no downloads; capped at 8 minutes. The body is bench/gpu_smoke.py.
#   bash bench/gpu_smoke.sh [--tiny] [--json out.json]     # --tiny: the same code on CPU, tiny shapes
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python3
exec timeout 480 "$PY" bench/gpu_smoke.py "$@"
