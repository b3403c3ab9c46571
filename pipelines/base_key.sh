#!/usr/bin/env bash
# Prints the base policy's cache key for a preset: the hash of the resolved configs of the three stages
# that build the base (sim record, import-logs, train-base), with paths left out. embedded.sh caches
# the base under ~/.cache/eventvla/base/<key>, and uses a checkpoint shipped in pipelines/base/<preset>/
# only when its provenance.json carries the same key. --cache-dir prints that cache folder instead
# (its name is the key), the one place that says where base builds are cached.
#
# Usage: pipelines/base_key.sh [--cache-dir] [PRESET]
set -euo pipefail
cd "$(dirname "$0")/.."
CACHE_DIR=0
if [[ ${1:-} == --cache-dir ]]; then CACHE_DIR=1; shift; fi
PRESET=${1:-default}
[[ -f pipelines/presets/$PRESET.sh ]] || { echo "unknown preset '$PRESET' (pipelines/presets/*.sh)" >&2; exit 2; }
# shellcheck source=/dev/null
source "pipelines/presets/$PRESET.sh"
EV=${EVENTVLA:-.venv/bin/eventvla}
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
key=$( { $EV sim record --print-config "${BASE_RECORD[@]}" output_dir=@;
         $EV import-logs --print-config "${IMPORT[@]}" output_dir=@;
         $EV train-base --print-config "${TRAIN_BASE[@]}" dataset_dir=@ output_dir=@; } | sha256sum | cut -c1-16)
if (( CACHE_DIR )); then
  echo "${EVENTVLA_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/eventvla}/base/$key"
else
  echo "$key"
fi
