#!/usr/bin/env bash
# Calibrate the QA flags on a folder of videos you know to be good (docs/qa-guide.md):
#   scripts/calibrate.sh DIR W [RECIPE]
# Every video in DIR (mp4, mov, mkv, webm) becomes its own subject; the recipe (default: the demo
# recipe with the real-video sync model) runs through its render stage into workspace W; then the
# sync model's leave-one-out check and every QA metric's distribution, with thresholds to paste.
set -euo pipefail
dir=${1:?usage: scripts/calibrate.sh DIR W [RECIPE]}
work=${2:?usage: scripts/calibrate.sh DIR W [RECIPE]}
recipe=${3:-}
vtfset=${VTFSET:-vtfset}
mkdir -p "$work"
manifest="$work.manifest.csv"
echo "video_id,path,subject_id" > "$manifest"
found=0
for f in "$dir"/*; do
  case "${f,,}" in *.mp4|*.mov|*.mkv|*.webm) ;; *) continue ;; esac
  id=$(basename "$f"); id=${id%.*}; id=${id//[^A-Za-z0-9_-]/_}
  echo "$id,$(realpath "$f"),$id" >> "$manifest"
  found=$((found + 1))
done
[ "$found" -ge 3 ] || { echo "$dir: $found video(s); calibration needs at least 3" >&2; exit 2; }
if [ -z "$recipe" ]; then
  recipe="$work.recipe.toml"
  "$(dirname "$0")/real-recipe.sh" "$recipe"
fi
"$vtfset" run --pipeline "$recipe" --manifest "$manifest" --workdir "$work" --until render --allow-failures
"$vtfset" qa sync-model --workdir "$work"
"$vtfset" qa calibrate "$work"
