"""The clean-label diagnostic: Algorithm 1 with the scripted expert answering each anchor's chunk request.

Algorithm 1 labels a pair with the error of the policy's chunk Â_j against what the demonstrator did;
a policy that is wrong in static scenes too makes noisy labels, and the decoder can learn no better
than them. In the sim the demonstrator is a program, so Â_j can be its own plan instead: the chunk the
scripted operator (:class:`~eventvla.sim.teleop.ScriptedTeleop`, in the mind it had at the anchor)
would command from frame j on, planned from the scene as perceived at the request
(:func:`eventvla.sim.expert.imagine_chunk`, as ``chunk_source=expert`` plans in closed loop). Until a
perturbation it equals the demonstration up to the imagined robot following its commands exactly; after
one the demonstrator reacts and the plan from before it does not; a distractor changes neither. One
``build-events labels=expert`` run then shows what the decoder reaches when the policy does not limit
the labels (docs/events.md, "Label levers").

The episode is re-simulated from its log: the MCAP metadata the recorder writes (``episode``: task,
condition, seed, static scene, distractors; ``eventvla``: layout, reaction delay, hand side, DART) fix
the world, the operator and the DART offsets, and physics is deterministic; the re-simulated commands
must equal the dataset's actions from some tick on (the importer may trim the first few ticks; else
:class:`ExpertLabelError`: the log is not the dataset's source).

Usage:
    chunks = expert_chunks("runs/sim/sim_logs/pick_place/dynamic/ep000003.mcap", actions, horizon=50)
    chunks.shape   # (T - H + 1, H, 4): the expert's chunk at every anchor, robot units
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eventvla.errors import InputError

#: The largest difference (robot units) between the re-simulated commands and the dataset's actions.
MATCH_TOL = 1e-4
#: The most ticks the importer may have trimmed from an episode's start (a stream whose first stamp
#: jittered past the first grid point).
MAX_SKIP = 5


class ExpertLabelError(InputError):
    """A dataset episode whose log cannot be re-simulated into its own actions (the message says why)."""


def _settings(source: Path) -> tuple[dict, dict]:
    from eventvla.sim.logs import read_metadata

    if source.suffix != ".mcap" or not source.is_file():
        raise ExpertLabelError(f"{source}: expected the sim recorder's MCAP log (its metadata fixes the episode)")
    meta = read_metadata(source)
    if "episode" not in meta or "eventvla" not in meta:
        raise ExpertLabelError(f"{source}: no 'episode'/'eventvla' metadata records: not written by `eventvla sim record`")
    return meta["episode"], meta["eventvla"]


def _simulate(world, seed: int, delay_s: float, hand_side: str, dart_noise, steps: int, plan=None) -> np.ndarray:
    """Replays the recorder's episode loop (operator, DART offsets) for ``steps`` ticks; returns the (steps, 4)
    commands. ``plan(t, mind, obs, scenes)`` is called at each tick before the operator acts."""
    from eventvla.sim.record import DartOffsets
    from eventvla.sim.teleop import ScriptedTeleop

    obs = world.reset()
    teleop = ScriptedTeleop(world, reaction_delay_s=delay_s, seed=seed, moved_hand_side=hand_side)
    dart = DartOffsets(dart_noise, seed)
    scenes, commands = [], []
    for t in range(steps):
        scenes.append(world.scene_snapshot())
        if plan is not None:
            plan(t, teleop, obs, scenes)
        commands.append(command := teleop.act(obs))
        obs = world.step(command if not dart.on else np.array([*(command[:3] + dart.step()), command[3]], np.float32))
    return np.asarray(commands, np.float32)


def expert_chunks(source: Path | str, actions: np.ndarray, horizon: int) -> np.ndarray:
    """The scripted expert's chunk at every anchor j = 0 .. T - H of a recorded sim episode.

    Args:
        source: The episode's MCAP log (the dataset sidecar's ``source``).
        actions: (T, 4) the dataset's actions of the episode (robot units), checked against the re-simulation.
        horizon: H.

    Returns:
        (T - H + 1, H, 4) float32 chunks in robot units.

    Raises:
        ExpertLabelError: not a sim MCAP log, or its re-simulation does not reproduce ``actions``.
    """
    from eventvla.sim.expert import imagine_chunk
    from eventvla.sim.record import DartNoise
    from eventvla.sim.scene import CONTROL_HZ
    from eventvla.sim.world import World, WorldConfig

    source = Path(source)
    info, rec = _settings(source)
    actions = np.asarray(actions, np.float32)
    steps = len(actions)
    wcfg = WorldConfig(task=info["task"], condition=info["condition"], seed=int(info["seed"]),
                       layout=rec.get("layout", "default"), static_scene=info.get("static_scene", "standing"),
                       time_limit_s=steps / CONTROL_HZ + 1.0, render=False, image_size=16)
    # (no distractors: they change no command, nobody reacts to them)
    delay_s = float(rec.get("reaction_delay_s", 0.3))
    dart = DartNoise(float(rec.get("dart_sigma_m", 0.0)), float(rec.get("dart_tau_s", 0.4)))
    last_anchor = MAX_SKIP + steps - horizon  # the dataset's frame 0 may be any of the first MAX_SKIP + 1 ticks
    chunks: list[np.ndarray] = []
    with World(wcfg) as world:
        # one pass: the plan of every tick an anchor can fall on (a clone plans: the operator is unchanged)
        commands = _simulate(world, wcfg.seed, delay_s, rec.get("moved_hand_side", "swerve"), dart, steps + MAX_SKIP,
                             plan=lambda t, mind, obs, scenes: chunks.append(imagine_chunk(
                                 mind.clone(), obs, t, scenes, horizon, mind.delay_steps, keep_minds=False)[0])
                             if t <= last_anchor else None)
    # the dataset's frame 0 is the first tick that every stream covers (the importer trims the rest): the
    # re-simulated commands say which
    first = next((o for o in range(MAX_SKIP + 1) if float(np.abs(commands[o:o + steps] - actions).max()) <= MATCH_TOL),
                 None)
    if first is None:
        worst = float(np.abs(commands[:steps] - actions).max())
        raise ExpertLabelError(f"{source}: the re-simulated operator's commands differ from the dataset's actions "
                               f"(by {worst:.2e} > {MATCH_TOL} from frame 0, and at every start up to "
                               f"{MAX_SKIP} ticks later): the log is not this episode's")
    chunks = chunks[first:first + steps - horizon + 1]
    return np.asarray(chunks, np.float32)  # (anchors first .. first + T - H: dataset frames 0 .. T - H)
