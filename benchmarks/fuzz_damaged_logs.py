"""Seeded fuzz of damaged logs: every one answers with an exit code and a message, never a traceback or a hang.

For each format (ROS 1 bag with lz4 chunks, MCAP with zstd chunks, rosbag2 sqlite3 folder) one tiny
sim-format episode is written, then ``--per-format`` copies are damaged (``eventvla.ingest.damage``:
flip, zero, cut, splice, header in turn, seed = copy index) and each is run through
``eventvla import-logs --dry-run`` and ``eventvla inspect-log`` in this process. A run that raises
anything but the CLI's own exit is a traceback; one that takes over ``--timeout-s`` is a hang. A
failed import (exit 1) must print one ``error:`` line naming the damaged log. Prints the tally of
exit codes per format and damage kind (a markdown table) and exits 1 if any case broke a rule.

Usage:
    MUJOCO_GL=egl HF_HUB_OFFLINE=1 .venv/bin/python benchmarks/fuzz_damaged_logs.py --per-format 50
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

FORMATS = {"bag": "ep.bag", "mcap": "ep.mcap", "rosbag2-sqlite3": "ep_r2"}


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang()


def write_original(root: Path, fmt: str) -> Path:
    from eventvla.ingest.synthetic import sim_messages, write_log

    msgs = sim_messages(seed=1, duration_s=1.0, image_hw=(16, 16))
    path = root / "original" / fmt / "pick_place" / "dynamic" / FORMATS[fmt]
    compression = {"bag": "lz4", "mcap": "zstd"}.get(fmt)
    return write_log(path, msgs, fmt=None if fmt in ("bag", "mcap") else fmt, chunk_bytes=4096,
                     compression=compression)


def run_case(log: Path, timeout_s: int) -> dict:
    """Exit codes of import-logs --dry-run and inspect-log on ``log``, and any rule broken."""
    from typer.testing import CliRunner

    from eventvla.cli import app

    out = {"problems": []}
    for name, args in (("import", ["import-logs", str(log), "--output", str(log.parent / "ds"), "--dry-run",
                                   "use_videos=false", "workers=1"]),
                       ("inspect", ["inspect-log", str(log)])):
        signal.alarm(timeout_s)
        try:
            res = CliRunner().invoke(app, args)
        except Hang:
            out[name], out["problems"] = "hang", [*out["problems"], f"{name}: hang"]
            continue
        finally:
            signal.alarm(0)
        if isinstance(res.exception, Hang):
            out[name] = "hang"
            out["problems"].append(f"{name}: hang")
            continue
        out[name] = res.exit_code
        if res.exception is not None and not isinstance(res.exception, SystemExit):
            out["problems"].append(f"{name}: traceback {type(res.exception).__name__}: {res.exception}")
        elif res.exit_code not in (0, 1, 3):
            out["problems"].append(f"{name}: exit code {res.exit_code}")
        elif res.exit_code == 1:
            errors = [line for line in res.output.splitlines() if line.startswith("error:")]
            if len(errors) != 1 or str(log) not in errors[0]:
                out["problems"].append(f"{name}: exit 1 without one error line naming the log: {res.output[-300:]}")
        if name == "import":
            out["output"] = res.output.strip().splitlines()[-1:] if res.output.strip() else []
    return out


def fuzz(per_format: int, timeout_s: int, work: Path) -> list[dict]:
    from eventvla.ingest.damage import KINDS, damage_log

    signal.signal(signal.SIGALRM, _alarm)
    cases = []
    for fmt in FORMATS:
        original = write_original(work, fmt)
        for seed in range(per_format):
            kind = KINDS[seed % len(KINDS)]
            log = work / "damaged" / fmt / f"{seed:03d}" / "pick_place" / "dynamic" / original.name
            log.parent.mkdir(parents=True)
            (shutil.copytree if original.is_dir() else shutil.copy2)(original, log)
            target = damage_log(log, kind, seed)
            t0 = time.perf_counter()
            case = {"format": fmt, "kind": kind, "seed": seed, "damaged": target.name, **run_case(log, timeout_s)}
            case["seconds"] = round(time.perf_counter() - t0, 3)
            cases.append(case)
    return cases


def tally_table(cases: list[dict]) -> str:
    """Markdown: per format and damage kind, the count of each import-logs exit code."""
    codes = sorted({str(c["import"]) for c in cases})
    lines = ["| format | damage | " + " | ".join(f"exit {c}" for c in codes) + " | tracebacks/hangs |",
             "|---|---|" + "---|" * (len(codes) + 1)]
    groups: dict[tuple[str, str], list[dict]] = {}
    for c in cases:
        groups.setdefault((c["format"], c["kind"]), []).append(c)
    for (fmt, kind), group in groups.items():
        count = Counter(str(c["import"]) for c in group)
        lines.append(f"| {fmt} | {kind} | " + " | ".join(str(count.get(code, 0)) for code in codes)
                     + f" | {sum(bool(c['problems']) for c in group)} |")
    for fmt in FORMATS:
        group = [c for c in cases if c["format"] == fmt]
        count = Counter(str(c["import"]) for c in group)
        lines.append(f"| **{fmt}** | all {len(group)} | " + " | ".join(f"**{count.get(code, 0)}**" for code in codes)
                     + f" | **{sum(bool(c['problems']) for c in group)}** |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-format", type=int, default=50, help="damaged copies per format")
    ap.add_argument("--timeout-s", type=int, default=30, help="a run longer than this is a hang")
    ap.add_argument("--json", type=Path, help="also write every case here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        cases = fuzz(args.per_format, args.timeout_s, Path(tmp))
        seconds = time.perf_counter() - t0
    print(tally_table(cases))
    broken = [c for c in cases if c["problems"]]
    for c in broken:
        print(f"BROKEN {c['format']} {c['kind']} seed {c['seed']}: {c['problems']}", file=sys.stderr)
    print(f"{len(cases)} damaged logs in {seconds:.1f} s; {len(broken)} broke a rule (traceback, hang, exit code, "
          "error line)")
    if args.json:
        args.json.write_text(json.dumps(cases, indent=1))
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
