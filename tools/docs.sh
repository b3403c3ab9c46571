#!/usr/bin/env bash
# Builds the documentation site (mkdocs.yml over docs/) in strict mode into site/: a broken link, a
# missing page or a page left out of the nav fails the build, and with it `make lint`.
#
# mkdocs lives in a small venv of its own, outside requirements.lock (changing the lock rebuilds the
# 6 GB environment): tools/docs-requirements.txt pins it and its dependencies, and the venv is built
# once per machine under ~/.cache/eventvla/docs-<hash of that file> (EVENTVLA_CACHE moves it). A second
# run finds it and only builds the site (about a second).
#
# Usage: tools/docs.sh [mkdocs build options]       (PYTHON=/path/to/python3 to choose the interpreter)
set -euo pipefail
cd "$(dirname "$0")/.."
REQ=tools/docs-requirements.txt
DOCS_ENV=${EVENTVLA_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/eventvla}/docs-$(sha256sum "$REQ" | cut -c1-12)

if [[ ! -f "$DOCS_ENV/.complete" ]]; then
  PY=${PYTHON:-$( [[ -x .venv/bin/python ]] && echo .venv/bin/python || command -v python3 )}
  echo "docs: building the docs venv $DOCS_ENV with $PY (first time only)" >&2
  rm -rf "$DOCS_ENV"
  mkdir -p "$(dirname "$DOCS_ENV")"
  "$PY" -m venv "$DOCS_ENV"
  # pip warns about every local index folder this machine lacks; keep errors, drop that noise.
  "$DOCS_ENV/bin/python" -m pip install -q --no-deps -r "$REQ" 2>&1 | { grep -v "is ignored: it is neither" || true; } >&2
  touch "$DOCS_ENV/.complete"
fi
# Not --quiet: it also silences the warnings that strict mode counts, and the build then passes.
if ! log=$("$DOCS_ENV/bin/python" -m mkdocs build --strict --site-dir site "$@" 2>&1); then
  echo "$log" | grep -v "^INFO" >&2
  echo "docs: the site does not build in strict mode (mkdocs.yml, docs/)" >&2
  exit 1
fi
