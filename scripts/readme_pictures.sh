#!/usr/bin/env bash
# The README's pictures, from a real run: docs/images/{study-variant,study-comparison,timeline,truth,
# evaluate,watch}.png.
#
#   bash scripts/readme_pictures.sh [RUNS_DIR]      (default runs/pictures; about 2 minutes on 2 cores)
#
# Renders with rrshot (the real Rerun viewer, headless on the CPU): set RRSHOT to its path (default
# ../shared/tools/rrshot); it needs `apt-get install -y mesa-vulkan-drivers libvulkan1`.
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-runs/pictures}
rrshot=${RRSHOT:-../shared/tools/rrshot}
mkdir -p docs/images
landscape study --quick --resolution 51 --out "$runs/study" --force --no-progress
landscape analyze "$runs/study/target-seed0.mcap" --timeline 10 -o "$runs/target-timeline.rrd" --force \
    --no-progress
landscape analyze "$runs/study/target-seed0.mcap" --truth -o "$runs/target-truth.rrd" --force --no-progress
landscape train --variant remedy --seed 6 --out "$runs/remedy" --no-rrd --force --no-progress
landscape evaluate "$runs/remedy/remedy-seed6.mcap" -o "$runs/remedy.evaluate.mcap" --force
landscape train --variant remedy --episodes 300 --out "$runs/watch" --no-rrd --force --no-progress
landscape watch "$runs/watch/remedy-seed0.mcap" --catch-up 24 --no-final --force --no-progress
RRSHOT_TAB=target "$rrshot" "$runs/study/study.rrd" docs/images/study-variant.png 1600 1000
RRSHOT_TAB=comparison "$rrshot" "$runs/study/study.rrd" docs/images/study-comparison.png 1600 1000
RRSHOT_TAB="target-seed0: Along training" RRSHOT_TIMELINE=step \
    "$rrshot" "$runs/target-timeline.rrd" docs/images/timeline.png 1600 1000
RRSHOT_TAB="target-seed0: Critic vs truth" "$rrshot" "$runs/target-truth.rrd" docs/images/truth.png 1600 1000
RRSHOT_VIEW="remedy: final error against start angle" \
    "$rrshot" "$runs/remedy.evaluate.rrd" docs/images/evaluate.png 1200 700
"$rrshot" "$runs/watch/remedy-seed0.watch.rrd" docs/images/watch.png 1600 1000
