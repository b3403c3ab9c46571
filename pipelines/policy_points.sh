#!/usr/bin/env bash
# Issue 38's policy-only budget points on a finished embedded run, each benchmarked on gap 0, gap 45 and
# the oracle (policy chunks; static and dynamic obstacle, moving and static target; the run's bundle):
#   base_alone   the base policy itself, no fine-tune
#   aux          the preset's fine-tune with the auxiliary scene-state loss on (aux.weight=0.2)
#   rehearsal    the preset's fine-tune with a quarter of each batch from the base corpus (off the paper)
# under <run>/points/<name>/; each stage is skipped when its output is complete (pipelines/lib.sh).
#
# Usage: pipelines/policy_points.sh RUN [PRESET]     (PRESET: the one RUN was made with; default: default)
# POINTS_TRIALS (default 40) sizes the benchmark. The rehearsal point needs the base corpus of PRESET
# built on this machine (~/.cache/eventvla/base/<key>/dataset: EVENTVLA_REBUILD_BASE=1 pipelines/embedded.sh).
set -euo pipefail
cd "$(dirname "$0")/.."
[[ $# -ge 1 ]] || { sed -n 2,11p "$0" >&2; exit 2; }
SOURCE_RUN=$1 PRESET=${2:-default}
[[ -e "$SOURCE_RUN/finetune/final" && -e "$SOURCE_RUN/bundle/_SUCCESS" ]] || {
  echo "$SOURCE_RUN: no finished fine-tune and bundle (run pipelines/embedded.sh first)" >&2; exit 2; }
# shellcheck source=/dev/null
source "pipelines/presets/$PRESET.sh"
RUN=$SOURCE_RUN/points
# shellcheck source=pipelines/lib.sh
source pipelines/lib.sh
CORPUS=$(pipelines/base_key.sh --cache-dir "$PRESET")/dataset
BENCH=("methods=[gap0,gap45,event_oracle]" trials="${POINTS_TRIALS:-40}"
       "settings=[static_obstacle,dynamic_obstacle,moving_target,moving_target_static]" bundle_dir="$SOURCE_RUN/bundle")
FT=("${FINETUNE[@]}" dataset_dir="$SOURCE_RUN/dataset" init_from="$SOURCE_RUN/base")

stage base_alone "$RUN/base_alone/benchmark/_SUCCESS" $EV benchmark "${BENCH[@]}" policy_dir="$SOURCE_RUN/base" \
  output_dir="$RUN/base_alone/benchmark"
stage aux-finetune "$RUN/aux/finetune/_SUCCESS" $EV finetune "${FT[@]}" aux.weight=0.2 output_dir="$RUN/aux/finetune"
stage aux "$RUN/aux/benchmark/_SUCCESS" $EV benchmark "${BENCH[@]}" policy_dir="$RUN/aux/finetune/final" \
  output_dir="$RUN/aux/benchmark"
if [[ -e "$CORPUS/_SUCCESS" ]]; then
  stage rehearsal-finetune "$RUN/rehearsal/finetune/_SUCCESS" $EV finetune "${FT[@]}" rehearsal.dataset_dir="$CORPUS" \
    rehearsal.share=0.25 output_dir="$RUN/rehearsal/finetune"
  stage rehearsal "$RUN/rehearsal/benchmark/_SUCCESS" $EV benchmark "${BENCH[@]}" \
    policy_dir="$RUN/rehearsal/finetune/final" output_dir="$RUN/rehearsal/benchmark"
else
  echo "[rehearsal] skipped: no base corpus at $CORPUS (EVENTVLA_REBUILD_BASE=1 pipelines/embedded.sh $PRESET builds it)"
fi
for point in base_alone aux rehearsal; do
  if [[ -e "$RUN/$point/benchmark/results.json" ]]; then echo "[$point] $RUN/$point/benchmark/table2.md, task2.md"; fi
done
