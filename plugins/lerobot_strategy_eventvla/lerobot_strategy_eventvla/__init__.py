"""lerobot's plugin hook for eventvla: importing it registers eventvla's types (see eventvla.lerobot_plugin)."""

import eventvla.lerobot_plugin  # noqa: F401
