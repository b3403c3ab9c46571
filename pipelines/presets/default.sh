# The embedded demo: 20 static + 80 dynamic demos per task, and 10 static + 20 dynamic more with distractors
# (scene changes that need no reaction: docs/sim.md), a 700-episode base corpus, the tiny pi05.
# Each array holds Hydra overrides for one stage (paths are set by pipelines/embedded.sh).
BASE_RECORD=(sim_preset=base_corpus)
# the distractor demos: the static ones are static demonstrations (the fine-tune reads them, the P90 thresholds
# of both estimators include them), the dynamic ones hold task perturbations and distractors in one episode
RECORD=(sim_preset=default episodes.distractor_static=10 episodes.distractor_dynamic=20)
IMPORT=(use_videos=false)  # PNG frames: training decodes them far faster than AV1 video on a CPU
# conf/train_base.yaml (10000 steps, every episode, the auxiliary loss at 0.2) with 84 px policy images:
# the 64 px frames upsampled to 36 patches a camera instead of 16 (docs/results.md, issue 26's 84 px point)
TRAIN_BASE=(policy.image_size=84)
# the fine-tune at a third of the default learning rate (optim.lr 1e-3): it keeps more of the base's re-planning on
# Task 2 (docs/results.md, issue 26's lighter fine-tunes); the image size is the base's (a fine-tune keeps it)
FINETUNE=(steps=600 checkpoint_every=200 policy.image_size=84 optim.lr=0.0003)
EVENTS=(batch_size=32 "label_dims=[x,y]")  # the label on the table-plane path: docs/events.md, "Event labels"
DECODER=(steps=2000)
CALIBRATE=()
# 40 held-out trials a cell (95 % intervals about +-15 points) on all 6 settings (the two distractor settings
# included: the schema's default); one video per cell; the robustness table:
# five methods on the two moving settings under fixed, jittered and spiking inference latency, 20 trials
BENCHMARK=(trials=40 video.enabled=true video.trials=1 "robustness.latencies=[fixed,jitter,spikes]")
BENCHMARK_EXPERT=(trials=40 "robustness.latencies=[fixed,jitter,spikes]")
