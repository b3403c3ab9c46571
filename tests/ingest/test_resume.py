"""An import killed midway leaves no dataset, and the rerun gives the dataset an uninterrupted run gives."""

import json

import pyarrow.parquet as pq
import pytest

from eventvla.ingest import import_logs


def dataset_content(root):
    """What must match between two imports: every data row, lerobot's info, the sidecar, non-image stats."""
    data = [pq.read_table(p).to_pylist() for p in sorted((root / "data").rglob("*.parquet"))]
    stats = {k: v for k, v in json.loads((root / "meta" / "stats.json").read_text()).items()
             if not k.startswith("observation.images")}
    return data, json.loads((root / "meta" / "info.json").read_text()), \
        (root / "meta" / "eventvla_episodes.jsonl").read_text(), stats


@pytest.mark.slow  # a real SIGKILL of a CLI subprocess (20 s); that a failed import leaves nothing is checked in-process (test_bad_inputs)
def test_killed_import_leaves_nothing_and_rerun_equals_uninterrupted(make_log, cfg_for, tmp_path, leftovers,
                                                                     sigkill_cli):
    for seed in range(1, 5):
        make_log(f"pick_place/{('static', 'dynamic')[seed % 2]}/ep{seed:06d}.mcap", seed=seed, duration_s=1.5)
    logs, out = tmp_path / "logs", tmp_path / "dataset"

    def writing():  # LeRobot has started writing: kill mid-write
        return any((p / "meta" / "info.json").is_file() for p in tmp_path.glob(".dataset.tmp-*"))

    sigkill_cli(["import-logs", str(logs), "--output", str(out), "use_videos=false", "workers=1"], ready=writing,
                timeout_s=120)
    assert not out.exists()
    assert leftovers(out) and leftovers(out)[0].startswith(".dataset.tmp-")  # what a crash leaves

    rerun = import_logs(cfg_for([logs]))
    assert rerun.exit_code == 0 and rerun.episodes == 4
    assert leftovers(out) == ["dataset"]  # the dead run's temporary folder is gone
    import_logs(cfg_for([logs], output=tmp_path / "reference"))
    assert dataset_content(out) == dataset_content(tmp_path / "reference")
