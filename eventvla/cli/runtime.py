"""``eventvla export``: the TorchScript deployment bundle (event estimator + thresholds + scheduler).

Usage:
    eventvla export --policy runs/sim/finetune/final --decoder runs/sim/decoder \
        --thresholds runs/sim/thresholds.json --output runs/sim/bundle
    eventvla export run_dir=runs/sim scheduler=event device=cuda dtype=bfloat16 output_dir=runs/sim/bundle_gpu
"""

from __future__ import annotations

from typing import Annotated

import typer

from eventvla.cli.common import (
    Overrides,
    PrintConfig,
    as_overrides,
    deprecated_flag,
    execute,
    register_schema,
)


def register(app: typer.Typer) -> None:
    register_schema("export", "eventvla.export:ExportConfig", argv=("export",))

    @app.command("export")
    def export(
        policy: Annotated[str | None, typer.Option("--policy", "-p", help="Fine-tuned policy checkpoint "
                                                   "(default: <run_dir>/finetune/final).")] = None,
        decoder: Annotated[str | None, typer.Option("--decoder", help="Decoder directory "
                                                    "(default: <run_dir>/decoder).")] = None,
        decoder_short: Annotated[str | None, typer.Option("-d", hidden=True)] = None,
        thresholds: Annotated[str | None, typer.Option("--thresholds", "-t", help="thresholds.json "
                                                       "(default: <run_dir>/thresholds.json).")] = None,
        output: Annotated[str | None, typer.Option("--output", "-o", help="Bundle folder to write "
                                                   "(default: <run_dir>/bundle).")] = None,
        print_config: PrintConfig = False,
        overrides: Overrides = None,
    ) -> None:
        """Export the deployment bundle: estimator.pt, decoder.pt (TorchScript), bundle.json.

        The estimator is the fine-tuned policy's own vision encoder (traced) followed by the event
        decoder (scripted): forward(anchor_features, current_images) -> score, encode(images),
        score_images(anchor_images, current_images); it loads with torch.jit.load alone. bundle.json (also
        embedded in each .pt as _extra_files) holds the per-task thresholds, the scheduler parameters
        (H, d, beta, rates, consecutive count; pick them with scheduler=<event|fixed_gap|sync|
        dynamicvla|rtc>) and provenance (versions, config, sha256 of the inputs). The scores are
        checked against the Python modules before the bundle is renamed into place.
        """
        from eventvla.export import ExportConfig, export_bundle

        def run(cfg: ExportConfig) -> None:
            import json

            out = export_bundle(cfg)

            meta = json.loads((out / "bundle.json").read_text())
            tasks = ", ".join(f"{t} {v:.4g}" for t, v in meta["thresholds"]["tasks"].items())
            typer.echo(f"wrote {out}/ (estimator {meta['estimator']['feature_shape']} features, "
                       f"max |bundle - python| {meta['verification']['max_abs_diff']:.2g}; thresholds: {tasks})")

        execute("export", ExportConfig, run, overrides, print_config,
                extra=as_overrides(policy_dir=policy, decoder_dir=decoder or deprecated_flag("-d", "--decoder", decoder_short),
                                   thresholds=thresholds, output_dir=output))
