#!/usr/bin/env bash
# The demo recipe judging sync with the real-video model and its default thresholds, written to $1
# (what scripts/calibrate.sh and scripts/defects.sh run when given no recipe).
set -euo pipefail
sed 's/^model = "synthetic"/model = "real"/; /^min_correlation = /d; /^min_confidence = /d' \
  "$(dirname "$0")/../pipelines/demo.toml" > "${1:?usage: scripts/real-recipe.sh OUT.toml}"
