#!/usr/bin/env bash
# The stock pi05 path at full size on a CPU, end to end, with random weights (no hub): a correctness
# and sizing run of a few frames, not a policy that works (docs/fullsize.md).
#
# Usage: pipelines/fullsize_cpu.sh [RUN_DIR]        (default runs/fullsize-cpu; make fullsize-cpu)
#
# Full depth (the stock 4.1 B pi05, float32: bfloat16 matmuls run at 0.24 GFLOP/s on this CPU against
# float32's 79): the build, one chunk forward and the feature hook (benchmarks/fullsize_cpu.py base),
# a LoRA fine-tune of all 18 gemma layers (a few steps, gradient checkpointing), the exported bundle
# (the 400 M-parameter SigLIP scripted) loaded with torch alone, a few lerobot-rollout ticks with the
# exported full-size policy, and one short eventvla replay trial through bundle and policy.
# Stock widths with fewer layers (variant pi05_shallow: 2 of 18 gemma layers, 3 of 27 SigLIP layers;
# every tensor shape, the vocabulary and the 200-token prompt stay stock), because 2 cores cannot
# label and train on all frames at full depth in the hour: the fine-tune that build-events labels
# with, build-events (and its check against the literal Algorithm 1), train-decoder, calibrate.
# The full-size bundle carries the decoder trained on pi05_shallow's features (same shapes): its
# scores are a size and load check, not a detector.
# Stages resume like embedded.sh's; each appends seconds and peak RSS to $RUN/timings.tsv.
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${1:-runs/fullsize-cpu}
# shellcheck source=pipelines/lib.sh
source pipelines/lib.sh
PY=${EVENTVLA_PYTHON:-.venv/bin/python}
TOK=$PWD/eventvla/policy/assets/tiny_tokenizer  # PaliGemma's tokenizer is gated: ids < 512, padded to 200
# The two variants (FULLSIZE_VARIANTS="tiny tiny" runs this script's every stage in minutes: its test).
read -r FULL_V SHALLOW_V <<< "${FULLSIZE_VARIANTS:-pi05 pi05_shallow}"
# pi05's preset, run on this CPU: float32, no autocast, the stand-in tokenizer.
POLICY=(policy=pi05 policy.dtype=float32 policy.device=cpu policy.tokenizer_dir="$TOK" mixed_precision=no)
FULL=("${POLICY[@]}" policy.variant="$FULL_V")
SHALLOW=("${POLICY[@]}" policy.variant="$SHALLOW_V")
# A fine-tune keeps its base's sizes (pi05's for the stock variants, the tiny preset's for the test's tiny):
# the overrides read from the checkpoint benchmarks/fullsize_cpu.py built, so that its rule is the only one.
base_sizes() {
  $PY -c 'import json, sys; c = json.load(open(sys.argv[1]))["policy_config"]
print("policy.image_size=%d policy.tokenizer_max_length=%d" % (c["image_size"], c["tokenizer_max_length"]))' "$1/eventvla.json"
}
TRAIN=(batch_size=1 gradient_checkpointing=true normalization=dataset cache_in_memory=true optim.warmup_steps=0
       log_every=1)

stage record "$RUN/sim_logs/record_summary.json" $EV sim record episodes.static=1 episodes.dynamic=1 image_size=224 \
  time_limit_s=2.0 workers=1 output_dir="$RUN/sim_logs"
stage import "$RUN/dataset/_SUCCESS" $EV import-logs use_videos=false workers=1 "topic_map.image_size=[224,224]" inputs="[$RUN/sim_logs]" \
  output_dir="$RUN/dataset"
stage base-pi05 "$RUN/pi05/base.json" $PY benchmarks/fullsize_cpu.py base --variant "$FULL_V" --dataset "$RUN/dataset" \
  --out "$RUN/pi05"
# shellcheck disable=SC2046  # base_sizes prints two plain overrides, split on purpose
stage finetune-pi05 "$RUN/finetune_pi05/_SUCCESS" $EV finetune "${FULL[@]}" $(base_sizes "$RUN/pi05/base") "${TRAIN[@]}" \
  steps=2 checkpoint_every=1 \
  dataset_dir="$RUN/dataset" init_from="$RUN/pi05/base" output_dir="$RUN/finetune_pi05"
stage base-shallow "$RUN/pi05_shallow/base.json" $PY benchmarks/fullsize_cpu.py base --variant "$SHALLOW_V" \
  --dataset "$RUN/dataset" --out "$RUN/pi05_shallow"
stage activations "$RUN/activations.json" $PY benchmarks/fullsize_cpu.py activations \
  --checkpoint "$RUN/pi05_shallow/base" --dataset "$RUN/dataset" --out "$RUN/activations.json"
# shellcheck disable=SC2046
stage finetune "$RUN/finetune/_SUCCESS" $EV finetune "${SHALLOW[@]}" $(base_sizes "$RUN/pi05_shallow/base") "${TRAIN[@]}" \
  steps=4 checkpoint_every=2 \
  dataset_dir="$RUN/dataset" init_from="$RUN/pi05_shallow/base" output_dir="$RUN/finetune"
stage build-events "$RUN/events/_SUCCESS" $EV build-events batch_size=4 "label_dims=[x,y]" dataset_dir="$RUN/dataset" \
  policy_dir="$RUN/finetune/final" output_dir="$RUN/events"
stage events-literal "$RUN/events_literal/_SUCCESS" $EV build-events batch_size=4 "label_dims=[x,y]" literal=true \
  "episodes=[0]" dataset_dir="$RUN/dataset" policy_dir="$RUN/finetune/final" output_dir="$RUN/events_literal"
stage events-check "$RUN/events_check.json" $PY benchmarks/fullsize_cpu.py compare-events --fast "$RUN/events" \
  --literal "$RUN/events_literal" --out "$RUN/events_check.json"
stage train-decoder "$RUN/decoder/_SUCCESS" $EV train-decoder steps=20 eval_every=10 checkpoint_every=10 batch_size=8 \
  events_dir="$RUN/events" output_dir="$RUN/decoder"
stage calibrate "$RUN/calibration/_SUCCESS" $EV calibrate decoder_dir="$RUN/decoder" events_dir="$RUN/events" \
  output_dir="$RUN/calibration" thresholds="$RUN/thresholds.json"
stage export "$RUN/bundle/_SUCCESS" $EV export policy_dir="$RUN/finetune_pi05/final" decoder_dir="$RUN/decoder" \
  thresholds="$RUN/thresholds.json" output_dir="$RUN/bundle"
stage bundle-cpu "$RUN/bundle_cpu.json" $PY benchmarks/fullsize_cpu.py bundle --bundle "$RUN/bundle" \
  --out "$RUN/bundle_cpu.json"
stage lerobot-policy "$RUN/lerobot_policy/config.json" $PY -m eventvla.lerobot_plugin.export_policy \
  "$RUN/finetune_pi05/final" "$RUN/lerobot_policy"
stage rollout "$RUN/rollout/rollout.json" .venv/bin/lerobot-rollout --strategy.type=eventvla \
  --strategy.output_dir="$RUN/rollout" --policy.path="$RUN/lerobot_policy" --device=cpu --inference.type=event \
  --inference.bundle="$RUN/bundle" --inference.bundle_task=pick_place --inference.clock=sim --inference.seed=1000 \
  --robot.type=eventvla_sim --robot.world.task=pick_place --robot.world.condition=dynamic --robot.world.seed=1000 \
  --robot.world.image_size=224 --robot.world.time_limit_s=0.5 \
  --task="pick up the red cube and place it on the plate" --fps=30 --play_sounds=false --status_interval_s=0
stage replay "$RUN/replay/summary.json" $EV replay method=event setting=dynamic_obstacle trials=1 time_limit_s=1.0 \
  bundle_dir="$RUN/bundle" policy_dir="$RUN/finetune_pi05/final" output_dir="$RUN/replay"
$PY benchmarks/fullsize_cpu.py report --run "$RUN"
