# The two front-door commands are `make demo` and `make test`; both bootstrap the environment.
SHELL := /bin/bash
PY := .venv/bin/python
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1
export TRANSFORMERS_OFFLINE := 1
# Freed memory is kept by glibc instead of being returned and faulted in again (slow on these VMs).
export MALLOC_TRIM_THRESHOLD_ := 1073741824
export MALLOC_MMAP_THRESHOLD_ := 1073741824

.PHONY: env test test-slow lint docs demo fullsize-cpu lock clean-env

env:
	@tools/bootstrap.sh

## Fast test suite (the one CI runs).
test: env
	$(PY) -m pytest -m "not slow and not gpu" -q

## Slow tests: full-size model builds, longer training, the smoke pipeline.
test-slow: env
	$(PY) -m pytest -m "slow" -q

## Ruff, the import contracts of pyproject.toml ([tool.importlinter]), then the docs site in strict mode.
lint: env
	.venv/bin/ruff check eventvla tests benchmarks pipelines tools
	.venv/bin/lint-imports
	tools/docs.sh

## The docs site (mkdocs.yml over docs/) in strict mode into site/; mkdocs in a pinned venv of its own.
docs: env
	tools/docs.sh

## The embedded pipeline on the default preset (see pipelines/README.md).
demo: env
	pipelines/embedded.sh default

## The stock pi05 at full size on this CPU, end to end with random weights (25 min, 18 GB; docs/fullsize.md).
fullsize-cpu: env
	pipelines/fullsize_cpu.sh runs/fullsize-cpu

## Re-resolve requirements.lock from pyproject.toml (needs network; commit the result).
lock:
	tools/lock.sh
