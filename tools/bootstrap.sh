#!/usr/bin/env bash
# Creates (once) the eventvla environment and links it at ./.venv.
#
# The heavy dependencies (about 6 GB, mostly torch's CUDA libraries) live in a shared environment
# under the user's cache, keyed by the hash of requirements.lock, so every clone on this machine
# reuses it. The optional extras (requirements-extras.lock: wandb and what it needs beyond the lock,
# about 80 MB) go into a shared folder of their own beside it, keyed by both locks, so adding an
# extra never rebuilds the 6 GB environment. Each clone gets a thin venv at ./.venv that sees the
# shared site-packages and the extras (through a .pth file) and holds only the editable install of
# this clone. Safe to run twice: the second run checks three stamps and returns in well under a second.
#
# Usage: tools/bootstrap.sh            (PYTHON=/path/to/python3.12 to choose the interpreter)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
LOCK=requirements.lock
lock_hash=$( (cat "$LOCK"; grep -v '^version' pyproject.toml | sed -n '/^dependencies/,/^]/p') | sha256sum | cut -c1-12)
ENV_ROOT=${EVENTVLA_ENV_ROOT:-${XDG_CACHE_HOME:-$HOME/.cache}/eventvla/envs}
SHARED="$ENV_ROOT/py312-$lock_hash"
THIN="$ROOT/.venv"
EXTRAS_LOCK=requirements-extras.lock
extras_hash=$( (echo "$lock_hash"; cat "$EXTRAS_LOCK" 2>/dev/null || true) | sha256sum | cut -c1-12)
EXTRAS="$ENV_ROOT/extras-py312-$extras_hash"
extras_ready() { [[ ! -f "$EXTRAS_LOCK" || -f "$EXTRAS/.complete" ]]; }
PLUGIN=plugins/lerobot_strategy_eventvla
plugin_hash=$( [[ -f "$PLUGIN/pyproject.toml" ]] && sha256sum "$PLUGIN/pyproject.toml" | cut -c1-12 || echo none)
clone_stamp="$lock_hash $extras_hash $(sha256sum pyproject.toml | cut -c1-12) $plugin_hash $ROOT"

if [[ -f "$THIN/.eventvla-stamp" && "$(cat "$THIN/.eventvla-stamp")" == "$clone_stamp" && -f "$SHARED/.complete" ]] \
    && extras_ready; then
  exit 0
fi

# pip warns about every local index folder this machine lacks; keep errors, drop that noise.
quiet() { "$@" 2>&1 | { grep -vE "is ignored: it is neither|BuildBackendWarning|^\s*$" || true; } >&2; }

is_py312() { [[ -n "$1" ]] && "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; }

find_python() {
  local c
  for c in "${PYTHON:-}" python3.12 python3 python; do
    if [[ -n "$c" ]] && command -v "$c" >/dev/null 2>&1 && is_py312 "$(command -v "$c")"; then command -v "$c"; return; fi
  done
  local roots=()
  command -v pyenv >/dev/null 2>&1 && roots+=("$(pyenv root)")
  roots+=("${PYENV_ROOT:-$HOME/.pyenv}")
  for r in "${roots[@]}"; do
    for c in $(ls -d "$r"/versions/3.12*/bin/python3 2>/dev/null | sort -rV); do
      if is_py312 "$c"; then echo "$c"; return; fi
    done
  done
  return 1
}

if [[ ! -f "$SHARED/.complete" ]]; then
  PY=$(find_python) || {
    echo "bootstrap: no Python 3.12 interpreter found (looked at \$PYTHON, python3.12, python3 and python on PATH," >&2
    echo "bootstrap: then pyenv's versions/3.12*). lerobot 0.6 needs Python 3.12: install it (e.g. 'pyenv install 3.12')," >&2
    echo "bootstrap: or point PYTHON=/path/to/python3.12." >&2
    exit 1
  }
  echo "bootstrap: building the shared environment $SHARED with $PY (first time only, several minutes)" >&2
  rm -rf "$SHARED.partial"
  mkdir -p "$ENV_ROOT"
  "$PY" -m venv "$SHARED.partial"
  quiet "$SHARED.partial/bin/python" -m pip install -q --upgrade "pip>=24"
  # The lock is a complete set: --no-deps keeps pip from resolving anything beyond it.
  quiet "$SHARED.partial/bin/python" -m pip install -q --no-deps -r "$LOCK"
  "$SHARED.partial/bin/python" -m pip check >&2 || { echo "bootstrap: 'pip check' failed on $LOCK" >&2; exit 1; }
  # venvs are not relocatable: rebuild the scripts' paths by recreating under the final name.
  mv "$SHARED.partial" "$SHARED"
  grep -rl "$SHARED.partial" "$SHARED/bin" 2>/dev/null | xargs -r sed -i "s#$SHARED.partial#$SHARED#g"
  touch "$SHARED/.complete"
fi

if ! extras_ready; then
  # Additive: installed with --no-deps into a folder of its own (the lock is complete beside
  # requirements.lock), checked with pip check over both, then renamed into place; a clone that
  # finishes second keeps the first one's folder.
  echo "bootstrap: installing the optional extras of $EXTRAS_LOCK into $EXTRAS (first time only)" >&2
  partial="$EXTRAS.partial-$$"
  rm -rf "$partial"
  quiet "$SHARED/bin/python" -m pip install -q --no-deps --target "$partial" -r "$EXTRAS_LOCK"
  PYTHONPATH="$partial" "$SHARED/bin/python" -m pip check >&2 || { echo "bootstrap: 'pip check' failed on $EXTRAS_LOCK" >&2; exit 1; }
  touch "$partial/.complete"
  mv -T "$partial" "$EXTRAS" 2>/dev/null || rm -rf "$partial"
fi

echo "bootstrap: linking $THIN to $SHARED" >&2
rm -rf "$THIN"
"$SHARED/bin/python" -m venv --without-pip "$THIN"
site_thin=$("$THIN/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
site_shared=$("$SHARED/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
echo "import site; site.addsitedir('$site_shared'); site.addsitedir('$EXTRAS')" > "$site_thin/_eventvla_shared_env.pth"
# Editable install of this clone only; build deps (setuptools) come from the shared env.
PYTHONWARNINGS=ignore quiet "$THIN/bin/python" -m pip install -q --no-deps --no-build-isolation -e "$ROOT"
# lerobot imports plugins by distribution name (lerobot_strategy_*): this one registers eventvla's
# policy type, sim robot, event engine and strategy with lerobot-rollout (eventvla/lerobot_plugin).
if [[ -f "$ROOT/$PLUGIN/pyproject.toml" ]]; then
  PYTHONWARNINGS=ignore quiet "$THIN/bin/python" -m pip install -q --no-deps --no-build-isolation -e "$ROOT/$PLUGIN"
fi
# The shared env's tools (lerobot-train, accelerate, torchrun, ruff, pytest) and the extras' (wandb) run
# with the thin interpreter so that they see this clone's eventvla and the extras.
for tool in "$SHARED"/bin/* "$EXTRAS"/bin/*; do
  [[ -e "$tool" ]] || continue
  name=$(basename "$tool")
  [[ -e "$THIN/bin/$name" ]] && continue
  if ! head -c 2 "$tool" | grep -q '#!'; then ln -s "$tool" "$THIN/bin/$name"; continue; fi
  printf '#!%s\n' "$THIN/bin/python" > "$THIN/bin/$name"
  tail -n +2 "$tool" >> "$THIN/bin/$name"
  chmod +x "$THIN/bin/$name"
done
echo "$clone_stamp" > "$THIN/.eventvla-stamp"
echo "bootstrap: ready ($("$THIN/bin/python" --version), env $SHARED)" >&2
