"""Factories for tiny sim-format logs (real rosbags / mcap writers) and import configs."""

from pathlib import Path

import pytest

from eventvla.config import load_config
from eventvla.ingest.config import ImportConfig
from eventvla.ingest.synthetic import sim_messages, write_log


def episode_meta(seed: int, task: str = "pick_place", condition: str = "dynamic") -> dict:
    return {"episode": {"instruction": f"do {task} {seed}", "task": task, "condition": condition,
                        "seed": str(seed), "episode": str(seed)}}


@pytest.fixture(scope="session")
def sim_logs(tmp_path_factory):
    """One static and one dynamic pick_place episode recorded by the real sim world, as MCAP and bag."""
    from eventvla.sim.record import EpisodeCounts, RecordConfig, record

    out = tmp_path_factory.mktemp("sim") / "logs"
    record(RecordConfig(output_dir=str(out), task="pick_place", condition="all", episodes=EpisodeCounts(1, 1),
                        format="both", image_size=64, workers=1, time_limit_s=3.0))
    return out


@pytest.fixture
def make_log(tmp_path):
    """make_log(name, msgs=None, fmt=None, **sim_kwargs) -> path of a log under tmp_path/logs."""

    def make(name: str, msgs=None, fmt: str | None = None, seed: int = 1, **kw) -> Path:
        msgs = msgs if msgs is not None else sim_messages(seed=seed, **kw)
        return write_log(tmp_path / "logs" / name, msgs, fmt=fmt, metadata=episode_meta(seed))

    return make


@pytest.fixture
def cfg_for(tmp_path):
    """cfg_for(paths, *overrides) -> ImportConfig composed from conf/import_logs.yaml (sim preset)."""

    def make(paths, *overrides: str, output: Path | None = None) -> ImportConfig:
        paths = [str(p) for p in ([paths] if isinstance(paths, str | Path) else paths)]
        out = output or tmp_path / "dataset"
        return load_config("import_logs", ImportConfig, [f"inputs=[{','.join(paths)}]", f"output_dir={out}",
                                                         "use_videos=false", "workers=1", *overrides])

    return make


@pytest.fixture
def leftovers():
    """leftovers(out) -> the output folder and its temporary siblings (what a failed import must not leave)."""

    def find(out: Path) -> list[str]:
        return sorted(p.name for p in out.parent.iterdir()
                      if p.name == out.name or p.name.startswith(f".{out.name}.tmp"))

    return find
