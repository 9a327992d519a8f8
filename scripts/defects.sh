#!/usr/bin/env bash
# Check that each picture flag catches its defect on videos you know to be good (docs/qa-guide.md):
#   scripts/defects.sh MANIFEST OUT [RECIPE]
# Writes OUT/KIND/ (the manifest's videos with one injected defect each: vtfset qa defects), runs the
# recipe (default: the demo recipe with the real-video sync model) on each as far as the stage whose
# flag it is for, and prints the flags raised on each: the share of clips that caught it.
set -euo pipefail
manifest=${1:?usage: scripts/defects.sh MANIFEST OUT [RECIPE]}
out=${2:?usage: scripts/defects.sh MANIFEST OUT [RECIPE]}
recipe=${3:-}
vtfset=${VTFSET:-vtfset}
mkdir -p "$out"
if [ -z "$recipe" ]; then
  recipe="$out/recipe.toml"
  "$(dirname "$0")/real-recipe.sh" "$recipe"
fi
"$vtfset" qa defects --manifest "$manifest" --out "$out" || true  # a video it cannot read is skipped
for kind in blur frozen shake second_face occluded_mouth still; do
  [ -f "$out/$kind/manifest.csv" ] || continue
  case $kind in occluded_mouth|still) until=mesh ;; *) until=crop ;; esac
  "$vtfset" run --pipeline "$recipe" --manifest "$out/$kind/manifest.csv" --workdir "$out/work-$kind" \
    --until "$until" --allow-failures > "$out/work-$kind.log" 2>&1
  echo "$kind: $("$vtfset" qa calibrate "$out/work-$kind" --early | grep '^flags raised')"
done
