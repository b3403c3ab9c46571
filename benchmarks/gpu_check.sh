#!/usr/bin/env bash
# The GPU check in one command: one JSON document on stdout, progress on stderr (benchmarks/gpu_check.py).
#   benchmarks/gpu_check.sh > gpu_check.json     # full size on one CUDA GPU, under 8 minutes on an H100
#   benchmarks/gpu_check.sh --tiny               # the tiny variant on the CPU (seconds; the fast suite runs it)
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
exec "${EVENTVLA_PYTHON:-.venv/bin/python}" benchmarks/gpu_check.py "$@"
