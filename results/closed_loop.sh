#!/usr/bin/env bash
# Re-measure the README's Tables II and III: every results/closed_loop/*.json is one nav.evaluate run (five
# loops: 2 outer + 3 inner) named ROW_MAP.json; then the README is re-rendered (python -m results.render).
#
#   bash results/closed_loop.sh ROW [MAP ...]   # one row on the given maps (default: all four)
#   bash results/closed_loop.sh yardstick       # rows privileged, privileged_plus007, privileged_minus007
#   bash results/closed_loop.sh baselines       # rows dtcore_agent, hsv, dtcore (vitjax_loop)
#   bash results/closed_loop.sh vit             # rows vit1_240, vit3_240_bf16, vit1_480_bf16 (vitjax_loop)
#   bash results/closed_loop.sh ground          # rows labels_ground, vit1_240_ground, vit1_240 (the authors'
#                                               # proportional form, same model), dtcore_agent_v022 (our speed)
#   INCIDENTS=1 bash results/closed_loop.sh ... # also --incidents $PLOTS/incidents/ROW_MAP (the causes column)
#   HOLD=2 bash results/closed_loop.sh ...      # hold every command 2 frames (--latency-frames 2), whatever the
#                                               # load: the hold an idle machine measures, so that rows can be
#                                               # driven side by side and rerun to the same result
#   bash results/closed_loop.sh layouts ROW     # ROW on random layouts 0-9 of vitjax_heldout_obstacles (SEEDS="3 4": some)
#                                               # (results/closed_loop/layouts/ROW_vitjax_heldout_obstacles_layoutK.json)
#
# Maps: lane scene on vitjax_loop (training) and vitjax_heldout; obstacles scene on vitjax_obstacles (training)
# and vitjax_heldout_obstacles. The ViT rows need runs/sim (train.run --preset sim) and runs/cpu (--preset cpu);
# the *_hard rows runs/sim_hard (--preset sim on make_dataset sim --poses hard --dress-objects, README Training).
# Camera 320x240 (what a 240 input sees), 640x480 for the 480 input; the privileged driver reads no camera and
# runs at 160x120. The ViT rows hold each command for its measured compute time, so run them on an otherwise idle
# machine (a loaded CPU drives worse); the baselines take a few ms per frame, one frame on an idle machine, and
# are pinned to it (--latency-frames 1) so that their rows do not depend on the load.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
PLOTS=${PLOTS:-runs/closed_loop}
ALL_MAPS=(vitjax_loop vitjax_heldout vitjax_obstacles vitjax_heldout_obstacles)

row_args() {  # the nav.evaluate arguments of a row
  case "$1" in
    privileged) echo "--baseline privileged --sim-resolution 160x120" ;;
    privileged_plus007) echo "--baseline privileged --offset 0.07 --sim-resolution 160x120" ;;
    privileged_minus007) echo "--baseline privileged --offset -0.07 --sim-resolution 160x120" ;;
    dtcore_agent) echo "--baseline dt-core-agent --max-seconds 300 --latency-frames 1 --sim-resolution 320x240" ;;
    dtcore_agent_v022) echo "--baseline dt-core-agent --speed 0.22 --max-seconds 300 --latency-frames 1 --sim-resolution 320x240" ;;
    dtcore) echo "--baseline dt-core --latency-frames 1 --sim-resolution 320x240" ;;
    labels_ground) echo "--baseline labels --controller ground --resolution 240 --latency-frames 1 --sim-resolution 320x240" ;;
    hsv) echo "--baseline hsv --resolution 240 --latency-frames 1 --sim-resolution 320x240" ;;
    vit3_240_bf16) echo "--run runs/cpu --resolution 240 --compute-dtype bfloat16 --sim-resolution 320x240" ;;
    vit1_480_bf16) echo "--run runs/sim --resolution 480 --compute-dtype bfloat16 --sim-resolution 640x480" ;;
    vit1_240) echo "--run runs/sim --resolution 240 --sim-resolution 320x240" ;;
    vit1_240_integrating) echo "--run runs/sim --resolution 240 --controller integrating --sim-resolution 320x240" ;;
    vit1_240_ground) echo "--run runs/sim --resolution 240 --controller ground --sim-resolution 320x240" ;;
    vit1_240_ground_distortion) echo "--run runs/sim --resolution 240 --controller ground --distortion --sim-resolution 320x240" ;;
    vit1_240_ground_domainrand) echo "--run runs/sim --resolution 240 --controller ground --domain-rand --sim-resolution 320x240" ;;
    vit1_240_ground_hard) echo "--run runs/sim_hard --resolution 240 --controller ground --sim-resolution 320x240" ;;
    vit1_240_ground_hard_distortion) echo "--run runs/sim_hard --resolution 240 --controller ground --distortion --sim-resolution 320x240" ;;
    vit1_240_ground_hard_domainrand) echo "--run runs/sim_hard --resolution 240 --controller ground --domain-rand --sim-resolution 320x240" ;;
    vit1_240_ground_v010) echo "--run runs/sim --resolution 240 --controller ground --speed 0.1 --max-seconds 300 --sim-resolution 320x240" ;;
    *) return 1 ;;
  esac
}

run_row() {  # run_row ROW MAP...
  local row=$1; shift
  local args; args=$(row_args "$row") || { echo "closed_loop.sh: unknown row '$row'" >&2; exit 2; }
  mkdir -p "$PLOTS"
  for map in "${@:-${ALL_MAPS[@]}}"; do
    local scene=lane
    [[ $map == *obstacles* ]] && scene=obstacles
    echo "== $row $map" >&2
    # shellcheck disable=SC2086  # the row's arguments are words
    "$PY" -m nav.evaluate $args --scene "$scene" --map "$map" --laps 5 \
      --json "results/closed_loop/${row}_${map}.json" --plot "$PLOTS/${row}_${map}.png" \
      ${INCIDENTS:+--incidents "$PLOTS/incidents/${row}_${map}"} ${HOLD:+--latency-frames "$HOLD"}
  done
}

run_layouts() {  # run_layouts ROW: the held-out obstacle map's random layouts 0-9
  local row=$1 map=vitjax_heldout_obstacles
  local args; args=$(row_args "$row") || { echo "closed_loop.sh: unknown row '$row'" >&2; exit 2; }
  mkdir -p "$PLOTS" results/closed_loop/layouts
  for seed in ${SEEDS:-0 1 2 3 4 5 6 7 8 9}; do
    echo "== $row $map layout $seed" >&2
    # shellcheck disable=SC2086
    "$PY" -m nav.evaluate $args --scene obstacles --map "$map" --layout random --seed "$seed" --laps 5 \
      --json "results/closed_loop/layouts/${row}_${map}_layout${seed}.json" --plot "$PLOTS/${row}_${map}_layout${seed}.png" \
      ${INCIDENTS:+--incidents "$PLOTS/incidents/${row}_${map}_layout${seed}"} ${HOLD:+--latency-frames "$HOLD"}
  done
}

case "${1:-}" in
  layouts) run_layouts "${2:?usage: bash results/closed_loop.sh layouts ROW}" ;;
  yardstick) for r in privileged privileged_plus007 privileged_minus007; do run_row "$r"; done ;;
  baselines)  # dt-core with its default parameter files on vitjax_loop only: it fails on the grass
    run_row dtcore_agent; run_row hsv; run_row dtcore vitjax_loop ;;
  ground)  # our controller form, with perfect perception and with the ViT, beside the authors' form and dt-core
    run_row labels_ground; run_row vit1_240_ground; run_row vit1_240; run_row dtcore_agent_v022 ;;
  vit)  # ViT-1 at 480 renders 640x480 frames and holds each command several frames: vitjax_loop only
    run_row vit1_240; run_row vit3_240_bf16; run_row vit1_480_bf16 vitjax_loop ;;
  "") echo "usage: bash results/closed_loop.sh yardstick|baselines|vit|ground|ROW [MAP ...]" >&2; exit 2 ;;
  *) row=$1; shift; run_row "$row" "$@" ;;
esac
"$PY" -m results.render
