# Issue 38's capacity point: the default preset with the `small` variant (1.1 M parameters, 2.9x `tiny`)
# for the base and its fine-tune; every other stage and budget as `default`, without the robustness tables.
# shellcheck source=pipelines/presets/default.sh
source pipelines/presets/default.sh
TRAIN_BASE+=(policy.variant=small)
FINETUNE+=(policy.variant=small)
BENCHMARK=(trials=40 video.enabled=true video.trials=1)
BENCHMARK_EXPERT=(trials=40)
