"""Event decoder latency at batch 1: eager vs torch.jit.script, on the CPU and (when available) a GPU.

The estimator runs at 15 Hz beside the policy, so the decoder's batch-1 latency is what matters.
Shapes: ``--shape tiny`` is the tiny pi05 at 56 px (2 cameras x 16 tokens x 64); ``--shape pi05`` the
real pi05 at 224 px (2 x 256 x 2048, pooled to 4 x 4 by default). Prints a table of median / p90
milliseconds and the scripted / eager ratio for each device.

Usage:
    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/decoder_latency.py --shape tiny --repeats 200
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from eventvla.events.decoder import DecoderConfig, EventDecoder

SHAPES = {"tiny": (2, 16, 64), "pi05": (2, 256, 2048)}


def time_ms(fns: dict, za: torch.Tensor, zn: torch.Tensor, repeats: int, warmup: int, cuda: bool) -> dict:
    """Per-call milliseconds of each function, interleaved call by call so that load from other
    processes on a shared machine hits every variant alike."""
    times = {name: [] for name in fns}
    with torch.no_grad():
        for _ in range(warmup):
            for fn in fns.values():
                fn(za, zn)
        if cuda:
            torch.cuda.synchronize()
        for _ in range(repeats):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                fn(za, zn)
                if cuda:
                    torch.cuda.synchronize()
                times[name].append((time.perf_counter() - t0) * 1e3)
    return {name: np.asarray(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", choices=sorted(SHAPES), default="tiny")
    parser.add_argument("--pool-grid", type=int, default=4)
    parser.add_argument("--d-model", type=int, default=64)
    parser.add_argument("--layers", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n_cams, tokens, width = SHAPES[args.shape]
    cfg = DecoderConfig(n_cams=n_cams, tokens=tokens, width=width, pool_grid=args.pool_grid, d_model=args.d_model,
                        n_layers=args.layers, score_scale=1.0)
    torch.manual_seed(0)
    model = EventDecoder(cfg).eval()
    n_params = sum(p.numel() for p in model.parameters())
    print(f"decoder: {args.shape} features {n_cams}x{tokens}x{width}, pool_grid {cfg.pool_grid}, d_model "
          f"{cfg.d_model}, {cfg.n_layers} layers, {n_params / 1e3:.1f} k params; batch 1, {args.repeats} repeats")
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"{'device':8s} {'mode':9s} {'median ms':>10s} {'p90 ms':>8s} {'vs eager':>9s}")
    for device in devices:
        m = model.to(device)
        scripted = torch.jit.script(m)
        za = torch.randn(1, n_cams, tokens, width, device=device)
        zn = torch.randn(1, n_cams, tokens, width, device=device)
        with torch.no_grad():
            assert torch.allclose(m(za, zn), scripted(za, zn), atol=1e-5)
        cuda = device == "cuda"
        times = time_ms({"eager": m, "scripted": scripted}, za, zn, args.repeats, args.warmup, cuda)
        eager = times["eager"]
        name = torch.cuda.get_device_name() if cuda else f"cpu x{args.threads}"
        for mode, t in times.items():
            print(f"{device:8s} {mode:9s} {np.median(t):10.3f} {np.percentile(t, 90):8.3f} "
                  f"{np.median(t) / np.median(eager):9.2f}   ({name})")


if __name__ == "__main__":
    main()
