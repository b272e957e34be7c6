#!/usr/bin/env bash
# The main job: set up, then run the paper's versions V1-V6 on the bundled data.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
for v in 1 2 3 4 5 6; do
  .venv/bin/dagpipe run "graphs/v$v.yaml"
done
