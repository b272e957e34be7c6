#!/usr/bin/env bash
# Set up (with Debian's chromium, for the headless-browser test of the HTML
# report), then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRA_PACKAGES=chromium bash scripts/setup.sh
.venv/bin/python -m pytest -q "$@"
