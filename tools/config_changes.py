"""Prints the fields of a command's resolved config that differ from its schema's defaults, as one line
of sorted JSON: what ``pipelines/base_key.sh`` hashes, so that a field added with a default that keeps
the old behaviour does not re-key the shipped base policy.

``--all`` prints every field instead (the resolved config, as written next to an artifact).

Usage:
    .venv/bin/python tools/config_changes.py sim record sim_preset=base_corpus output_dir=@
    .venv/bin/python tools/config_changes.py --all train-base steps=20 dataset_dir=@ output_dir=@ \
        --then import-logs use_videos=false output_dir=@
"""

from __future__ import annotations

import json
import sys

import eventvla.cli  # noqa: F401  (its command modules register their config schemas)
from eventvla.cli.common import SCHEMAS, resolve_schema
from eventvla.config import load_config, non_default, to_dict
from eventvla.errors import EventvlaError


def main(argv: list[str]) -> int:
    """``argv``: ``--all`` or not, then one or more commands separated by ``--then``, each the command's
    words as typed after ``eventvla`` and its Hydra overrides; prints one line per command."""
    every = argv[:1] == ["--all"]
    argv = argv[1:] if every else argv
    commands: list[list[str]] = [[]]
    for word in argv:
        if word == "--then":
            commands.append([])
        else:
            commands[-1].append(word)
    for command in commands:
        if (code := _print(command, every)) != 0:
            return code
    return 0


def _print(argv: list[str], every: bool) -> int:
    for name, (words, schema) in sorted(SCHEMAS.items(), key=lambda item: -len(item[1][0])):
        if tuple(argv[: len(words)]) == words:
            try:
                cfg = load_config(name, resolve_schema(schema), argv[len(words):])
            except EventvlaError as err:
                print(f"error: {err}", file=sys.stderr)
                return err.exit_code
            print(json.dumps(to_dict(cfg) if every else non_default(cfg), sort_keys=True))
            return 0
    known = sorted(" ".join(words) for words, _ in SCHEMAS.values())
    print(f"error: no command {' '.join(argv[:2])!r} takes a config (commands: {', '.join(known)})", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
