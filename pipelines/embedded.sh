#!/usr/bin/env bash
# The embedded pipeline, end to end, as the CLI calls a user would type:
#   sim logs -> LeRobot dataset -> (cached) tiny base policy -> LoRA fine-tune -> event pairs
#   -> event decoder -> P90 thresholds -> TorchScript bundle -> closed-loop benchmark -> report.
#
# Usage: pipelines/embedded.sh [PRESET] [RUN_DIR]      (PRESET: smoke | default; see pipelines/presets/)
#
# Each stage is skipped when its output carries its completion marker, so a rerun finishes only
# what is missing and an interrupted run resumes (the stages themselves resume from checkpoints).
# The base policy, which stands in for pi05's pretraining, is built once per machine under
# ~/.cache/eventvla/base/<hash of its configs> and reused, the way a downloaded checkpoint would be.
set -euo pipefail
cd "$(dirname "$0")/.."
PRESET=${1:-default}
RUN=${2:-runs/$PRESET}
[[ -f pipelines/presets/$PRESET.sh ]] || { echo "unknown preset '$PRESET' (pipelines/presets/*.sh)" >&2; exit 2; }
# shellcheck source=/dev/null
source "pipelines/presets/$PRESET.sh"
# shellcheck source=pipelines/lib.sh
source pipelines/lib.sh

# --- the base policy (shipped, or built once per machine and cached by its configs' hash) ---------
# pipelines/base/<preset>/ may ship a base built by these same configs (provenance.json says by which
# command, commit and machine); it is used when its key matches and no cached build exists.
# EVENTVLA_REBUILD_BASE=1 ignores it and builds the base here (three stages, under an hour on 2 cores).
BASE=$(pipelines/base_key.sh --cache-dir "$PRESET")
base_key=${BASE##*/}
SHIPPED=pipelines/base/$PRESET
shipped_key=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["key"])' \
  "$SHIPPED/provenance.json" 2>/dev/null || true)
if [[ ${EVENTVLA_REBUILD_BASE:-0} != 1 && ! -e "$BASE/train/_SUCCESS" && "$shipped_key" == "$base_key" ]]; then
  echo "[base] shipped checkpoint $SHIPPED/final (key $base_key; $SHIPPED/provenance.json; EVENTVLA_REBUILD_BASE=1 rebuilds it)"
  ln -sfn "$PWD/$SHIPPED/final" "$RUN/base"
else
  if [[ -n "$shipped_key" && "$shipped_key" != "$base_key" ]]; then
    echo "[base] $SHIPPED was built from other configs (key $shipped_key, these give $base_key): building the base"
  fi
  mkdir -p "$BASE"
  stage base-record "$BASE/logs/record_summary.json" $EV sim record "${BASE_RECORD[@]}" output_dir="$BASE/logs"
  stage base-import "$BASE/dataset/_SUCCESS" $EV import-logs "${IMPORT[@]}" inputs="[$BASE/logs]" output_dir="$BASE/dataset"
  stage train-base "$BASE/train/_SUCCESS" $EV train-base "${TRAIN_BASE[@]}" dataset_dir="$BASE/dataset" output_dir="$BASE/train"
  ln -sfn "$BASE/train/final" "$RUN/base"
fi

# --- the method on this run's demonstrations ---------------------------------------------------
stage record "$RUN/sim_logs/record_summary.json" $EV sim record "${RECORD[@]}" output_dir="$RUN/sim_logs"
stage import "$RUN/dataset/_SUCCESS" $EV import-logs "${IMPORT[@]}" inputs="[$RUN/sim_logs]" output_dir="$RUN/dataset"
stage finetune "$RUN/finetune/_SUCCESS" $EV finetune "${FINETUNE[@]}" dataset_dir="$RUN/dataset" \
  init_from="$RUN/base" output_dir="$RUN/finetune"
stage build-events "$RUN/events/_SUCCESS" $EV build-events "${EVENTS[@]}" dataset_dir="$RUN/dataset" \
  policy_dir="$RUN/finetune/final" output_dir="$RUN/events"
estimator_stages "$RUN/events" "$RUN/finetune/final"  # train-decoder, calibrate, export (pipelines/lib.sh)
stage benchmark "$RUN/benchmark/_SUCCESS" $EV benchmark "${BENCHMARK[@]}" bundle_dir="$RUN/bundle" \
  policy_dir="$RUN/finetune/final" output_dir="$RUN/benchmark"
# The same comparison with the scripted expert answering every request: the scheduler without the policy.
stage benchmark-expert "$RUN/benchmark_expert/_SUCCESS" $EV benchmark "${BENCHMARK_EXPERT[@]}" chunk_source=expert \
  bundle_dir="$RUN/bundle" policy_dir="$RUN/finetune/final" output_dir="$RUN/benchmark_expert"
# The report is cheap and always rebuilt from whatever the stages left.
$EV report run_dir="$RUN"
