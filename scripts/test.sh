#!/usr/bin/env bash
# Set up (with Debian's chromium, for the headless-browser test of the HTML
# report), then run the whole test suite on every core; extra arguments go to
# pytest (`-n 0` runs it in one process).
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRA_PACKAGES=chromium bash scripts/setup.sh
.venv/bin/ruff check .  # lint ([tool.ruff] in pyproject.toml)
.venv/bin/ruff format --check .  # the code as the formatter writes it
.venv/bin/mypy  # types: strict on dagpipe/, mypy's defaults on stages/ ([tool.mypy] in pyproject.toml)
.venv/bin/python -m pytest -q -n auto "$@"  # one worker per core (pytest-xdist)
