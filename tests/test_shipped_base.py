"""The base policy shipped in pipelines/base/default: built by the default preset's current configs (else
`make demo` silently rebuilds it for an hour), and a working tiny pi05 checkpoint for the sim world."""

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from eventvla.policy.adapter import load_policy
from eventvla.runtime.api import observation_frame
from eventvla.sim.world import World, WorldConfig

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "pipelines" / "base" / "default"


@pytest.fixture(scope="module")
def provenance():
    return json.loads((SHIPPED / "provenance.json").read_text())


def test_shipped_base_key_is_the_default_presets_current_key(provenance):
    key = subprocess.run([REPO / "pipelines/base_key.sh", "default"], check=True, capture_output=True,
                         text=True, timeout=300).stdout.strip()
    assert provenance["key"] == key, (
        f"pipelines/base/default was built from other configs (key {provenance['key']}, the preset now gives "
        f"{key}); rebuild and ship it: {provenance['rebuild']}")
    assert provenance["preset"] == "default" and "EVENTVLA_REBUILD_BASE=1" in provenance["rebuild"]


def _flat(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def test_every_field_the_shipped_base_was_built_with_is_unchanged(provenance):
    """The key hashes only the fields set away from their defaults, so a changed default would slip past
    it: every field of the configs the base recorded must still resolve to the value it was built with
    (a field added since is absent from the record; the key test above holds it at its default)."""
    current = json.loads(subprocess.run([REPO / "pipelines/base_key.sh", "--configs", "default"], check=True,
                                        capture_output=True, text=True, timeout=300).stdout)
    assert set(current) == set(provenance["configs"]) == {"sim record", "import-logs", "train-base"}
    for stage, built in provenance["configs"].items():
        now, then = _flat(current[stage]), _flat(built)
        assert len(then) > 10
        changed = {k: (then[k], now.get(k, "<gone>")) for k in then if now.get(k, "<gone>") != then[k]}
        assert not changed, (f"{stage}: fields under pipelines/base/default changed value (shipped, now): {changed}; "
                             f"rebuild and ship it: {provenance['rebuild']}")


def test_shipped_base_loads_and_predicts_a_chunk_for_the_sim_world(provenance):
    handle = load_policy(SHIPPED / "final", expect_variant="tiny", device="cpu")
    assert handle.num_parameters() == provenance["train"]["num_parameters"]
    assert [c.rsplit(".", 1)[-1] for c in handle.cameras] == ["front", "wrist"]
    with World(WorldConfig(image_size=96, seed=1000)) as world:
        obs = world.reset()
    out = handle.predict_chunk(handle.make_batch([observation_frame(obs, handle.cameras)]), handle.flow_noise([0]))
    actions = out.actions.numpy()
    assert actions.shape == (1, handle.chunk_size, handle.action_dim) and np.isfinite(actions).all()
    # only the policy ships (no optimizer state), and it stays small enough for git
    files = [p for p in SHIPPED.rglob("*") if p.is_file()]
    assert not any("checkpoints" in p.parts for p in files)
    assert sum(p.stat().st_size for p in files) < 20e6
