"""An import killed midway leaves no dataset, and the rerun gives the dataset an uninterrupted run gives."""

import json
import os
import signal
import subprocess
import sys
import time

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
def test_killed_import_leaves_nothing_and_rerun_equals_uninterrupted(make_log, cfg_for, tmp_path, leftovers):
    for seed in range(1, 5):
        make_log(f"pick_place/{('static', 'dynamic')[seed % 2]}/ep{seed:06d}.mcap", seed=seed, duration_s=1.5)
    logs, out = tmp_path / "logs", tmp_path / "dataset"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", "from eventvla.cli import main; main()", "import-logs", str(logs),
                             "--output", str(out), "use_videos=false", "workers=1"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            tmp = [p for p in tmp_path.glob(".dataset.tmp-*") if (p / "meta" / "info.json").is_file()]
            if tmp:  # LeRobot has started writing: kill mid-write
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the import finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not out.exists()
    assert leftovers(out) and leftovers(out)[0].startswith(".dataset.tmp-")  # what a crash leaves

    rerun = import_logs(cfg_for([logs]))
    assert rerun.exit_code == 0 and rerun.episodes == 4
    assert leftovers(out) == ["dataset"]  # the dead run's temporary folder is gone
    import_logs(cfg_for([logs], output=tmp_path / "reference"))
    assert dataset_content(out) == dataset_content(tmp_path / "reference")
