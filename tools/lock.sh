#!/usr/bin/env bash
# Re-resolves requirements.lock from pyproject.toml in a scratch venv (network needed), then
# requirements-extras.lock: what the optional extras (wandb) add on top of it, every pin of
# requirements.lock kept (tools/bootstrap.sh installs the extras beside the shared environment).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-$(ls -d "$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")"/versions/3.12*/bin/python3 | sort -rV | head -1)}
scratch=$(mktemp -d)
"$PY" -m venv "$scratch/venv"
"$scratch/venv/bin/pip" install -q -e ".[dev]" setuptools wheel
"$scratch/venv/bin/pip" check
"$scratch/venv/bin/pip" freeze --all --exclude-editable | grep -vE '^(pip|eventvla)==' > requirements.lock
"$scratch/venv/bin/pip" install -q -c requirements.lock -e ".[wandb]"
"$scratch/venv/bin/pip" check
"$scratch/venv/bin/pip" freeze --all --exclude-editable | grep -vE '^(pip|eventvla)==' | grep -vxFf requirements.lock \
  > requirements-extras.lock
rm -rf "$scratch"
echo "requirements.lock: $(wc -l < requirements.lock) packages; requirements-extras.lock: $(wc -l < requirements-extras.lock)"
