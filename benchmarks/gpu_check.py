"""The GPU check of the stock pi05 path in one call: runs the full-size benchmarks one after another, each
under its own time limit, and prints one JSON document (``benchmarks/gpu_check.sh`` is the command).

Checks: the bf16 feature-equality test (tests/policy/test_lerobot07.py, ``-m gpu``); the chunk latency
at batch 1 and 8 and with RTC, SigLIP frames per second and LoRA steps per second at batch 8
(policy_pi05_gpu.py); the bundle estimator's rate on CUDA (runtime_bundle_latency.py); a few hundred
anchors of build-events at full size (events_build.py). Beside them, the published anchors to compare
with. ``--tiny`` runs the same checks on the tiny variant on the CPU in seconds (the fast suite does, so
that a refactor cannot break this script unseen).

Usage:
    benchmarks/gpu_check.sh > gpu_check.json          # one H100: under 8 minutes
    benchmarks/gpu_check.sh --tiny                    # the CPU smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Published numbers the full-size results are read against (README, "Planning a GPU job").
ANCHORS = {
    "pi05_chunk_ms_rtx4090_triton": [22, 28],
    "pi05_chunk_ms_l40s_lerobot_torch_compile": 57,
    "estimator_hz_rtx3090_paper": 15,
}


def checks(tiny: bool, work: Path) -> dict[str, list[str]]:
    py = sys.executable
    bench = ROOT / "benchmarks"
    if tiny:
        policy = ["--variant", "tiny", "--device", "cpu", "--runs", "2", "--lora-steps", "2", "--lora-batch", "2"]
        bundle = ["--part", "cpu", "--iters", "3", "--warmup", "1"]
        events = ["--pi05-gpu", "--variant", "tiny", "--device", "cpu", "--frames", "55", "--episodes", "1",
                  "--gpu-batches", "8"]
    else:
        policy = ["--runs", "10", "--lora-steps", "5", "--lora-batch", "8"]
        bundle = ["--part", "cuda", "--iters", "50"]
        events = ["--pi05-gpu", "--frames", "200", "--episodes", "2", "--gpu-batches", "16", "32"]
    return {
        "bf16_feature_equality": [py, "-m", "pytest", "-q", "-rA", "-m", "gpu", "-p", "no:cacheprovider",
                                  str(ROOT / "tests/policy/test_lerobot07.py")],
        "policy": [py, str(bench / "policy_pi05_gpu.py"), *policy],
        "bundle_estimator": [py, str(bench / "runtime_bundle_latency.py"), *bundle],
        "build_events": [py, str(bench / "events_build.py"), *events, "--work", str(work / "events")],
    }


def last_json(text: str) -> dict | None:
    """The last top-level JSON object a script printed (each prints one, possibly after progress lines)."""
    lines = text.splitlines()
    for i in range(len(lines) - 1, -1, -1):
        if lines[i] == "{":
            try:
                return json.loads("\n".join(lines[i:]))
            except json.JSONDecodeError:
                continue
    return None


def run_check(cmd: list[str], timeout_s: float) -> dict:
    start = time.perf_counter()
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
                             env={**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"})
    except subprocess.TimeoutExpired:
        return {"ok": False, "seconds": round(time.perf_counter() - start, 1), "error": f"timed out after {timeout_s} s"}
    out = {"ok": res.returncode == 0, "rc": res.returncode, "seconds": round(time.perf_counter() - start, 1)}
    parsed = last_json(res.stdout)
    if parsed is not None:
        out["result"] = parsed
    elif "pytest" in cmd:
        summary = [ln for ln in res.stdout.splitlines() if ln.startswith(("PASSED", "FAILED", "SKIPPED", "ERROR"))
                   or "relative feature difference" in ln or " passed" in ln or " skipped" in ln]
        out["result"] = {"lines": summary[-6:]}
        out["ok"] = res.returncode in (0, 5) and not any(ln.startswith(("FAILED", "ERROR")) for ln in summary)
    if not out["ok"] or parsed is None and "pytest" not in cmd:
        out["stderr_tail"] = res.stderr[-1500:]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="the tiny variant on the CPU (the fast suite's smoke run)")
    ap.add_argument("--work", type=Path, default=None, help="scratch directory (default: a temporary one)")
    ap.add_argument("--timeout-s", type=float, default=150, help="per check")
    args = ap.parse_args(argv)
    import tempfile

    import torch

    work = args.work or Path(tempfile.mkdtemp(prefix="gpu_check_"))
    doc = {"mode": "tiny-cpu" if args.tiny else "full-size-cuda", "torch": torch.__version__,
           "device": torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
           "anchors": ANCHORS, "checks": {}}
    if not args.tiny and not torch.cuda.is_available():
        doc["error"] = "CUDA not available: the full-size check needs a GPU (--tiny runs the CPU smoke check)"
        print(json.dumps(doc, indent=2))
        return 3
    start = time.perf_counter()
    for name, cmd in checks(args.tiny, work).items():
        if name == "bf16_feature_equality" and not torch.cuda.is_available():
            doc["checks"][name] = {"ok": True, "seconds": 0.0, "skipped": "needs CUDA (a bf16 autocast test)"}
            continue
        doc["checks"][name] = run_check(cmd, args.timeout_s)
        print(f"{name}: {'ok' if doc['checks'][name]['ok'] else 'FAILED'} ({doc['checks'][name]['seconds']} s)",
              file=sys.stderr, flush=True)
    doc["seconds"] = round(time.perf_counter() - start, 1)
    doc["ok"] = all(c["ok"] for c in doc["checks"].values())
    print(json.dumps(doc, indent=2))
    return 0 if doc["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
