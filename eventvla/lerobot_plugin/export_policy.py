"""``python -m eventvla.lerobot_plugin.export_policy CHECKPOINT OUT``: a policy folder for lerobot's tools.

Writes what ``lerobot-rollout --policy.path=OUT`` loads (``eventvla.policy.adapter.export_lerobot_checkpoint``:
the LoRA merged into its base, ``config.json`` of type ``eventvla_pi05`` with the variant sizes,
lerobot's processor files, the tokenizer, eventvla's metadata). CHECKPOINT is an eventvla policy
checkpoint or a training run folder (its ``final/``); one fine-tuned with one adapter per task is
exported for one task (``--task pick_place``).
"""

from __future__ import annotations

import argparse

from eventvla.policy.adapter import export_lerobot_checkpoint


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m eventvla.lerobot_plugin.export_policy",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="eventvla policy checkpoint (e.g. runs/sim/finetune/final)")
    parser.add_argument("out", help="output folder for lerobot's --policy.path")
    parser.add_argument("--task", default=None, help="with one LoRA adapter per task (finetune adapters=per_task): "
                        "the task whose adapter is exported (merged); the engine's --inference.bundle_task")
    args = parser.parse_args(argv)
    print(export_lerobot_checkpoint(args.checkpoint, args.out, task=args.task))


if __name__ == "__main__":
    main()
