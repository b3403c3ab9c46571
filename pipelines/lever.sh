#!/usr/bin/env bash
# A label lever as a budget point on a finished embedded run: the event stages again with the lever's
# overrides (build-events, unless the lever has none for it, train-decoder, calibrate, export), then the
# benchmark's estimator rows (event, event_featdist; policy chunks), all under <run>/levers/<name>/ with
# the policy and dataset of <run>. Each stage is skipped when its
# output is complete (pipelines/lib.sh), so a rerun finishes what is missing.
#
# Usage: pipelines/lever.sh RUN NAME [build-events overrides...] [-- train-decoder overrides...]
#   pipelines/lever.sh runs/default k4 noise_samples=4          # Â_j as the mean of 4 flow-noise draws
#   pipelines/lever.sh runs/default front -- "decoder.cameras=[0]" # the decoder reads the front camera only
#   pipelines/lever.sh runs/default annotated labels=annotated     # labels from the perturbation markers
#   pipelines/lever.sh runs/default expert labels=expert           # the clean-label diagnostic (sim only)
# LEVER_PRESET (default: default) names the preset whose EVENTS / DECODER / CALIBRATE / BENCHMARK
# overrides the lever starts from (the lever's own come last); LEVER_TRIALS (default: the preset's) and
# LEVER_SETTINGS (default: every setting) size the benchmark.
set -euo pipefail
cd "$(dirname "$0")/.."
[[ $# -ge 2 ]] || { sed -n 2,15p "$0" >&2; exit 2; }
SOURCE_RUN=$1 NAME=$2
shift 2
EVENTS_LEVER=() DECODER_LEVER=()
while [[ $# -gt 0 && $1 != -- ]]; do EVENTS_LEVER+=("$1"); shift; done
[[ ${1:-} == -- ]] && shift
DECODER_LEVER=("$@")
[[ -e "$SOURCE_RUN/finetune/final" && -e "$SOURCE_RUN/dataset/_SUCCESS" ]] || {
  echo "$SOURCE_RUN: no finished fine-tune and dataset (run pipelines/embedded.sh first)" >&2; exit 2; }
PRESET=${LEVER_PRESET:-default}
# shellcheck source=/dev/null
source "pipelines/presets/$PRESET.sh"
RUN=$SOURCE_RUN/levers/$NAME
# shellcheck source=pipelines/lib.sh
source pipelines/lib.sh
POLICY=$SOURCE_RUN/finetune/final
BENCH=("${BENCHMARK[@]}" "methods=[event,event_featdist]" "robustness.latencies=[]" video.enabled=false)
[[ -n ${LEVER_TRIALS:-} ]] && BENCH+=("trials=$LEVER_TRIALS")
[[ -n ${LEVER_SETTINGS:-} ]] && BENCH+=("settings=$LEVER_SETTINGS")

EVENTS_DIR=$RUN/events
if [[ ${#EVENTS_LEVER[@]} -eq 0 ]]; then
  EVENTS_DIR=$SOURCE_RUN/events  # a decoder-only lever: the run's own event pairs
else
  stage build-events "$RUN/events/_SUCCESS" $EV build-events "${EVENTS[@]}" "${EVENTS_LEVER[@]}" \
    dataset_dir="$SOURCE_RUN/dataset" policy_dir="$POLICY" output_dir="$RUN/events"
fi
estimator_stages "$EVENTS_DIR" "$POLICY" "${DECODER_LEVER[@]}"  # train-decoder, calibrate, export (pipelines/lib.sh)
stage benchmark "$RUN/benchmark/_SUCCESS" $EV benchmark "${BENCH[@]}" bundle_dir="$RUN/bundle" \
  policy_dir="$POLICY" output_dir="$RUN/benchmark"
echo "[$NAME] decoder: $RUN/decoder/metrics.json; thresholds: $RUN/thresholds.json; benchmark: $RUN/benchmark/"
