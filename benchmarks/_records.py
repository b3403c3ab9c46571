"""What the scripts that read a benchmark's trial records share: one summary a method, printed as JSON."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

from eventvla.io import atomic_write_text
from eventvla.sim.trials import trial_records


def add_arguments(parser: argparse.ArgumentParser, setting: str, setting_help: str) -> None:
    parser.add_argument("--bench", required=True, help="a benchmark's output folder (trials/<method>/<setting>/)")
    parser.add_argument("--methods", nargs="+", default=["gap0", "gap45"])
    parser.add_argument("--setting", default=setting, help=setting_help)
    parser.add_argument("--out", default="", help="also write the JSON here")


def per_method(args: argparse.Namespace, summarise: Callable[[list[dict]], dict]) -> dict:
    """``{method: summarise(its records)}`` for ``args.methods`` in ``args.setting``, printed (and written
    to ``args.out``) as JSON; a cell without records exits with the folder and the methods that ran."""
    result = {}
    for method in args.methods:
        try:
            result[method] = summarise(trial_records(args.bench, method, args.setting))
        except FileNotFoundError as err:
            raise SystemExit(str(err)) from err
    text = json.dumps(result, indent=1)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    print(text)
    return result
