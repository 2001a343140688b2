#!/usr/bin/env bash
# Re-measure the README's Tables II and III: every results/closed_loop/*.json, one nav.evaluate run each
# (five loops: 2 outer + 3 inner), then re-render the README.
#
#   bash results/closed_loop.sh yardstick   # privileged driver, centred and offset 7 cm, on all four maps
#   bash results/closed_loop.sh baselines   # dt-core (its defaults, its agent.yaml) and HSV lines
#   bash results/closed_loop.sh vit         # needs runs/sim (train.run --preset sim) and runs/cpu (--preset cpu)
#
# Maps: lane -> vitjax_loop (training) and vitjax_heldout; obstacles -> vitjax_obstacles (training) and
# vitjax_heldout_obstacles. Camera 320x240 (what a 240 input sees), 640x480 for the 480 input; the privileged
# driver reads no camera and runs at 160x120. Run on an otherwise idle machine: a slow policy holds its commands
# for more frames (the latency model), so a loaded CPU drives worse.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=results/closed_loop
PLOTS=${PLOTS:-runs/closed_loop}
mkdir -p "$PLOTS"
MAPS=("lane vitjax_loop" "lane vitjax_heldout" "obstacles vitjax_obstacles" "obstacles vitjax_heldout_obstacles")

each_map() {  # each_map NAME ARGS...: one five-loop run per map, results/closed_loop/NAME_MAP.json
  local name=$1; shift
  for pair in "${MAPS[@]}"; do
    local scene=${pair% *} map=${pair#* }
    echo "== $name $map" >&2
    "$PY" -m nav.evaluate "$@" --scene "$scene" --map "$map" --laps 5 \
      --json "$OUT/${name}_${map}.json" --plot "$PLOTS/${name}_${map}.png"
  done
}

case "${1:-}" in
  yardstick)
    each_map privileged --baseline privileged --sim-resolution 160x120
    each_map privileged_plus007 --baseline privileged --offset 0.07 --sim-resolution 160x120
    each_map privileged_minus007 --baseline privileged --offset -0.07 --sim-resolution 160x120 ;;
  baselines)
    each_map dtcore_agent --baseline dt-core-agent --max-seconds 300 --sim-resolution 320x240
    each_map dtcore --baseline dt-core --sim-resolution 320x240
    each_map hsv --baseline hsv --resolution 240 --sim-resolution 320x240 ;;
  vit)
    each_map vit1_240_bf16 --run runs/sim --resolution 240 --compute-dtype bfloat16 --sim-resolution 320x240
    each_map vit3_240_bf16 --run runs/cpu --resolution 240 --compute-dtype bfloat16 --sim-resolution 320x240
    each_map vit1_480_bf16 --run runs/sim --resolution 480 --compute-dtype bfloat16 --sim-resolution 640x480 ;;
  *) echo "usage: bash results/closed_loop.sh yardstick|baselines|vit" >&2; exit 2 ;;
esac
"$PY" -m results.render
