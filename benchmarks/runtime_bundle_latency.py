"""Latency of the bundle's event estimator (vision encoder + decoder) at batch 1.

What is timed is one runtime evaluation: ``estimator(anchor_features, current_images)`` (the anchor
features are cached from the policy's forward; the current images go through the vision encoder,
then the decoder). Baseline, side by side: the same computation with the eager Python modules.

Parts:
  * ``cpu``: the tiny variant (random init) on the CPU, float32, exported with ``write_bundle``.
  * ``cuda`` (when CUDA is available): the full-size pi05 SigLIP (so400m, 224 px, 256 tokens x 2048
    after the projector) with random weights, plus a decoder of the default size, in bfloat16
    (autocast at trace time) and float32. Goal: >= 60 Hz. Self-contained: it builds the policy shapes
    on the meta device through the adapter and materialises only the vision encoder (about 0.4 B
    parameters), so it needs no checkpoint and little memory.

Usage:
    OMP_NUM_THREADS=2 python benchmarks/runtime_bundle_latency.py --part cpu
    python benchmarks/runtime_bundle_latency.py --part cuda --out bundle_latency_gpu.json
    python benchmarks/runtime_bundle_latency.py --part cpu --variant pi05   # full size on the CPU (slow)
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402

NAMES = ["x", "y", "z", "gripper"]


def _features(cams: int, camera_px: int) -> dict:
    feats = {f"observation.images.cam{i}": {"dtype": "image", "shape": (camera_px, camera_px, 3)}
             for i in range(cams)}
    feats["observation.state"] = {"dtype": "float32", "shape": (4,), "names": NAMES}
    feats["action"] = {"dtype": "float32", "shape": (4,), "names": NAMES}
    return feats


def _vision_encoder(variant: str, cams: int, camera_px: int, policy_px: int, device: str):
    """policy.vision_encoder() of a random-init policy, built through the adapter.

    The policy is built on the meta device (shapes only: the full pi05 would be 4 B parameters) and
    only the vision encoder's copy is materialised on ``device`` with random weights.
    """
    from eventvla.policy import adapter
    from eventvla.policy.variants import PolicyConfig, get_variant

    pcfg = PolicyConfig(variant=variant, image_size=policy_px, device="cpu")
    spec = get_variant(variant)
    # build_policy(device="meta") trips over lerobot 0.6.1's device check (PI05Config rejects "meta")
    # and PI05Policy.__init__'s model.to(config.device); so: a CPU config, switched to "meta" after
    # its validation, built under the meta default device with the adapter's variant swap
    config = adapter._lerobot_config(spec, pcfg, _features(cams, camera_px), "cpu")
    config.device = "meta"
    with adapter._variant_swap(spec), torch.device("meta"):
        policy = adapter.PolicyHandle(adapter.PI05Policy(config), spec, pcfg, None, None)
    enc = policy.vision_encoder().to_empty(device=device)
    gen = torch.Generator(device="cpu").manual_seed(0)
    with torch.no_grad():
        for name, p in enc.named_parameters():
            if p.ndim == 1:
                p.fill_(1.0 if name.endswith("weight") else 0.0)  # norms 1, biases 0
            else:
                p.copy_(torch.randn(p.shape, generator=gen) * 0.02)
        for name, b in enc.named_buffers():
            if "position_ids" in name:  # to_empty leaves buffers uninitialised
                b.copy_(torch.arange(b.shape[-1]).expand_as(b))
    tokens = (policy_px // policy.spec.vision.patch_size) ** 2
    return enc.eval(), (cams, tokens, policy.spec.vlm.width), tuple(policy.config.image_resolution)


def _time(fn, iters: int, warmup: int, cuda: bool) -> dict:
    with torch.no_grad():
        for _ in range(warmup):
            fn()
        if cuda:
            torch.cuda.synchronize()
        samples = []
        for _ in range(iters):
            start = time.perf_counter()
            fn()
            if cuda:
                torch.cuda.synchronize()
            samples.append(time.perf_counter() - start)
    samples.sort()
    med = statistics.median(samples)
    return {"median_ms": 1e3 * med, "p90_ms": 1e3 * samples[int(0.9 * (len(samples) - 1))],
            "min_ms": 1e3 * samples[0], "hz": 1.0 / med, "iters": iters}


def bench(variant: str, device: str, dtype: str, cams: int, camera_px: int, policy_px: int,
          iters: int, warmup: int) -> dict:
    """Exports a bundle from random-init modules and times it against the eager modules."""
    from eventvla.events.decoder import DecoderConfig, EventDecoder
    from eventvla.export import write_bundle
    from eventvla.runtime.bundle import PARTS, load_bundle

    t0 = time.perf_counter()
    enc, (n, tokens, width), resolution = _vision_encoder(variant, cams, camera_px, policy_px, device)
    torch.manual_seed(0)
    dcfg = DecoderConfig(n_cams=n, tokens=tokens, width=width, score_scale=0.05)  # default architecture
    decoder = EventDecoder(dcfg).to(device).eval()
    meta = {"estimator_inputs": {"cameras": [f"observation.images.cam{i}" for i in range(cams)],
                                 "image_shape": [3, camera_px, camera_px], "resolution": list(resolution)},
            "thresholds": {"tasks": {"bench": 1.0}}, "scheduler": {}, "provenance": {"benchmark": True}}
    build_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        out = write_bundle(Path(tmp) / "bundle", enc, decoder, meta, {"tasks": {}}, device=device, dtype=dtype)
        export_s = time.perf_counter() - t0
        est = load_bundle(out).estimator
        diff = json.loads((out / "bundle.json").read_text())["verification"]["max_abs_diff"]
        size_mb = sum((out / p).stat().st_size for p in PARTS.values()) / 2**20
    cuda = device.startswith("cuda")
    images = torch.rand(1, cams, 3, camera_px, camera_px, device=device)
    anchor = est.encode(torch.rand(1, cams, 3, camera_px, camera_px, device=device))
    autocast = torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16,
                              enabled=dtype == "bfloat16")

    def eager():
        with autocast:
            return decoder(anchor, enc(images))

    res = {
        "variant": variant, "device": device, "dtype": dtype, "cams": cams, "camera_px": camera_px,
        "policy_px": policy_px, "feature_shape": [n, tokens, width],
        "vision_params_M": sum(p.numel() for p in enc.parameters()) / 1e6,
        "decoder_params_M": sum(p.numel() for p in decoder.parameters()) / 1e6,
        "bundle_MiB": size_mb, "build_s": build_s, "export_s": export_s, "verify_max_abs_diff": diff,
        "bundle_estimator": _time(lambda: est(anchor, images), iters, warmup, cuda),
        "bundle_vision_only": _time(lambda: est.encode(images), iters, warmup, cuda),
        "eager_estimator": _time(eager, iters, warmup, cuda),
    }
    res["bundle_vs_eager_speed"] = res["eager_estimator"]["median_ms"] / res["bundle_estimator"]["median_ms"]
    if cuda:
        res["gpu"] = torch.cuda.get_device_name()
        res["meets_60hz"] = res["bundle_estimator"]["hz"] >= 60.0
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", choices=("cpu", "cuda", "all"), default="all")
    ap.add_argument("--variant", default=None, help="policy variant (default: tiny on cpu, pi05 on cuda)")
    ap.add_argument("--dtype", default=None, help="cpu part: float32 (default) or bfloat16")
    ap.add_argument("--cams", type=int, default=2)
    ap.add_argument("--camera-px", type=int, default=None, help="camera images (default 128 tiny, 224 pi05)")
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("OMP_NUM_THREADS", "2")))
    ap.add_argument("--out", default=None, help="also write the results as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    results = {"torch": torch.__version__, "threads": args.threads, "runs": []}
    if args.part in ("cpu", "all"):
        variant = args.variant or "tiny"
        px = 224 if variant == "pi05" else 56
        results["runs"].append(bench(variant, "cpu", args.dtype or "float32", args.cams,
                                     args.camera_px or (224 if variant == "pi05" else 128), px,
                                     args.iters, args.warmup))
    if args.part in ("cuda", "all"):
        if not torch.cuda.is_available():
            print("CUDA not available: skipping the full-size GPU part", file=sys.stderr)
        else:
            variant = args.variant or "pi05"
            px = 224 if variant == "pi05" else 56
            for dtype in ("bfloat16", "float32"):
                results["runs"].append(bench(variant, "cuda", dtype, args.cams, args.camera_px or px, px,
                                             args.iters, args.warmup))
                torch.cuda.empty_cache()
    for run in results["runs"]:
        b, e = run["bundle_estimator"], run["eager_estimator"]
        print(f"{run['variant']:5s} {run['device']:4s} {run['dtype']:8s} cams={run['cams']} "
              f"{run['camera_px']}px->{run['policy_px']}px features={run['feature_shape']}: bundle "
              f"{b['median_ms']:.2f} ms ({b['hz']:.0f} Hz, p90 {b['p90_ms']:.2f}) | vision only "
              f"{run['bundle_vision_only']['median_ms']:.2f} ms | eager {e['median_ms']:.2f} ms "
              f"(bundle/eager speed x{run['bundle_vs_eager_speed']:.2f})")
    print(json.dumps(results, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
