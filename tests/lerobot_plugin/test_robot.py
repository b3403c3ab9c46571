"""The plugin's robot (``--robot.type=eventvla_sim``) renders in a fresh shell: no MUJOCO_GL, no display.

lerobot-rollout imports the plugin and connects the robot in a process whose environment the user's
shell gave it; the README's rollout example must not need a variable exported first.
"""

import json
import os
import subprocess
import sys

SCRIPT = """
import json, os
from eventvla.lerobot_plugin.robot import EventvlaSim, EventvlaSimConfig
from eventvla.sim.world import WorldConfig
robot = EventvlaSim(EventvlaSimConfig(world=WorldConfig(image_size=32, seed=1000)))
robot.connect()
obs = robot.get_observation()
robot.send_action({m: obs[m] for m in ("x.pos", "y.pos", "z.pos", "gripper.pos")})
print(json.dumps({"gl": os.environ.get("MUJOCO_GL"), "ticks": robot.ticks,
                  "shapes": {k: list(v.shape) for k, v in obs.items() if hasattr(v, "shape")},
                  "mean": float(obs["front"].mean())}))
"""


def test_the_sim_robot_renders_with_mujoco_gl_unset():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    res = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["gl"] == "egl" and out["ticks"] == 1
    assert out["shapes"] == {"front": [32, 32, 3], "wrist": [32, 32, 3]}
    assert 0 < out["mean"] < 255  # a rendered scene, not a blank frame
