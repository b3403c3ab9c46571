"""``python -m eventvla.lerobot_plugin ARGS``: ``lerobot-rollout ARGS`` with eventvla's types registered.

The same as ``lerobot-rollout`` where the ``lerobot_strategy_eventvla`` distribution is installed
(``tools/bootstrap.sh`` installs it); this entry point needs only eventvla.
"""

from lerobot.scripts.lerobot_rollout import main

import eventvla.lerobot_plugin  # noqa: F401  (registers the policy, robot, engine and strategy types)

if __name__ == "__main__":
    main()
