"""eventvla inside lerobot's own tools: what ``lerobot-rollout`` needs to run an eventvla policy and bundle.

Importing this package registers, with lerobot's draccus registries:

* ``--policy.type`` ``eventvla_pi05`` (:mod:`eventvla.policy.adapter`): pi05 built with the variant sizes
  recorded in the checkpoint (write one with ``eventvla.policy.adapter.export_lerobot_checkpoint``);
* ``--robot.type=eventvla_sim`` (:mod:`.robot`): the MuJoCo world as a robot;
* ``--inference.type=event`` (:mod:`.engine`): the event-triggered engine on eventvla's runtime;
* ``--strategy.type=eventvla`` (:mod:`.strategy`): lerobot's base strategy that installs the event
  engine (lerobot's engine factory is closed) and writes the episode's outcome and accounting.

lerobot imports third-party plugins by *distribution* name (``lerobot_{robot,camera,teleoperator,
policy,env,strategy}_*``), so the checkout ships a one-file distribution, ``plugins/
lerobot_strategy_eventvla``, that imports this package; ``tools/bootstrap.sh`` installs it beside
eventvla. Without it, ``python -m eventvla.lerobot_plugin ARGS`` is the same command line.

This is the one eventvla package besides the adapters that imports lerobot (``lerobot.robots``,
``lerobot.inference``, ``lerobot.rollout``; the policy classes stay in the adapter); the import
contracts in pyproject.toml name it.

Usage:
    lerobot-rollout --strategy.type=eventvla --strategy.output_dir=runs/rollout/event \
        --inference.type=event --inference.bundle=runs/sim/bundle --inference.bundle_task=pick_place \
        --policy.path=runs/sim/lerobot_policy --robot.type=eventvla_sim --robot.world.task=pick_place \
        --task="pick up the red cube and place it on the plate" --device=cpu
"""

from eventvla.lerobot_plugin import engine, robot, strategy  # noqa: F401  (registration on import)
from eventvla.policy import adapter  # noqa: F401  (registers the eventvla_pi05 policy type)
