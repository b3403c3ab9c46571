"""The LeRobot dataset keys eventvla reads and writes (lerobot's own names; one place to spell them).

Usage:
    from eventvla.keys import ACTION, STATE, image_key
    frame[image_key("front")], frame[STATE], frame[ACTION]
"""

from __future__ import annotations

#: Proprioceptive state (lerobot's ``OBS_STATE``).
STATE = "observation.state"
#: The commanded action (lerobot's ``ACTION``).
ACTION = "action"
#: Privileged simulator state (lerobot's ``OBS_ENV_STATE``; pusht's keypoints): training-time
#: supervision only, never a policy input.
ENV_STATE = "observation.environment_state"
#: The language instruction of a frame.
TASK = "task"
#: Camera features are ``observation.images.<camera>`` (lerobot's ``OBS_IMAGES`` + ".").
IMAGE_PREFIX = "observation.images."
#: Per-stream receive stamps written by the importer: ``stamp.<stream>``.
STAMP_PREFIX = "stamp."


def image_key(camera: str) -> str:
    """The feature key of a camera: ``front`` -> ``observation.images.front`` (a full key stays as it is)."""
    return camera if camera.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + camera


def camera_name(key: str) -> str:
    """The camera of a feature key: ``observation.images.front`` -> ``front`` (a bare name stays as it is)."""
    return key[len(IMAGE_PREFIX):] if key.startswith(IMAGE_PREFIX) else key


def image_keys(features: dict) -> list[str]:
    """The camera feature keys of a feature dict, in its order."""
    return [k for k in features if k.startswith(IMAGE_PREFIX)]
