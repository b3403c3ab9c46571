#!/usr/bin/env bash
# Prints the base policy's cache key for a preset: the hash of what the resolved configs of the three
# stages that build the base (sim record, import-logs, train-base) set away from their schemas'
# defaults, with paths left out (tools/config_changes.py). A field added later with a default that
# keeps the old behaviour therefore leaves the key as it was; a changed value, preset or override
# changes it. (Changing an existing field's default changes what the base would be without changing
# the key: tests/test_shipped_base.py compares every field with the configs the shipped base records.)
# embedded.sh caches the base under ~/.cache/eventvla/base/<key>, and uses a checkpoint shipped in
# pipelines/base/<preset>/ only when its provenance.json carries the same key. --cache-dir prints that
# cache folder instead (its name is the key), the one place that says where base builds are cached;
# --configs prints the three resolved configs in full, one JSON object (what the shipped base records).
#
# Usage: pipelines/base_key.sh [--cache-dir | --configs] [PRESET]
set -euo pipefail
cd "$(dirname "$0")/.."
MODE=key
if [[ ${1:-} == --cache-dir ]]; then MODE=cache-dir; shift; elif [[ ${1:-} == --configs ]]; then MODE=configs; shift; fi
PRESET=${1:-default}
[[ -f pipelines/presets/$PRESET.sh ]] || { echo "unknown preset '$PRESET' (pipelines/presets/*.sh)" >&2; exit 2; }
# shellcheck source=/dev/null
source "pipelines/presets/$PRESET.sh"
PY=${EVENTVLA_PYTHON:-.venv/bin/python}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
stages() {  # $1: "" (the changed fields) or --all; one line per stage, one process for the three
  $PY tools/config_changes.py $1 sim record "${BASE_RECORD[@]}" output_dir=@ \
    --then import-logs "${IMPORT[@]}" output_dir=@ \
    --then train-base "${TRAIN_BASE[@]}" dataset_dir=@ output_dir=@
}
if [[ $MODE == configs ]]; then
  stages --all | $PY -c 'import json, sys; print(json.dumps(dict(zip(["sim record", "import-logs", "train-base"],
    map(json.loads, sys.stdin.read().splitlines()))), indent=2, sort_keys=True))'
  exit
fi
key=$(stages "" | sha256sum | cut -c1-16)
if [[ $MODE == cache-dir ]]; then
  echo "${EVENTVLA_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/eventvla}/base/$key"
else
  echo "$key"
fi
