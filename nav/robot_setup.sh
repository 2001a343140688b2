#!/usr/bin/env bash
# Set up what the Duckiebot link (nav/robot/duckiebot.py) needs outside pip, idempotently: the Debian package
# libturbojpeg0, which PyTurboJPEG (duckietown-sdk's camera JPEG decoder) loads at import. As root, like
# sim/setup.sh (apt-get; `apt-get update` only if the install fails without it). The Python side is the extra:
#   .venv/bin/pip install -e '.[robot]'
# Usage: bash nav/robot_setup.sh       (does nothing when the package is already installed)
set -euo pipefail
PKG=libturbojpeg0

if dpkg-query -W -f='${Status}' "$PKG" 2>/dev/null | grep -q "install ok installed"; then
  echo "robot_setup.sh: $PKG is installed"
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "robot_setup.sh: need root to install the Debian package $PKG" >&2
  exit 1
fi
echo "robot_setup.sh: installing the Debian package $PKG"
export DEBIAN_FRONTEND=noninteractive
apt-get install -y --no-install-recommends "$PKG" >/dev/null 2>&1 \
  || { apt-get update -qq && apt-get install -y --no-install-recommends "$PKG"; }
