#!/usr/bin/env bash
# Set up the Duckietown simulator for vitjax, idempotently, from the project's own files:
#   1. Debian packages xvfb libgl1-mesa-dri libglu1-mesa (apt-get, as root; `apt-get update` only if
#      the install fails without it),
#   2. a python3.11 venv at $VITJAX_SIM_VENV (default <repo>/.simvenv) with sim/requirements.txt,
#   3. a smoke check: the server's --selftest (own Xvfb, one frame, one label map).
# Usage: bash sim/setup.sh            (re-running is cheap: pip is skipped when nothing changed)
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/.." && pwd)"
VENV="${VITJAX_SIM_VENV:-$REPO/.simvenv}"
PY="${VITJAX_SIM_PYTHON:-python3.11}"
REQ="$HERE/requirements.txt"

apt_install() {  # apt_install PKG...: install, refreshing the package lists only when needed
  if [ "$(id -u)" != 0 ]; then
    echo "setup.sh: need root to install Debian packages: $*" >&2; exit 1
  fi
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y --no-install-recommends "$@" >/dev/null 2>&1 \
    || { apt-get update -qq && apt-get install -y --no-install-recommends "$@"; }
}

missing=()
for pkg in xvfb libgl1-mesa-dri libglu1-mesa; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
command -v "$PY" >/dev/null || missing+=(python3.11)
if ! "$PY" -c "import ensurepip, venv" >/dev/null 2>&1; then missing+=(python3.11-venv); fi
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup.sh: installing Debian packages: ${missing[*]}"
  apt_install "${missing[@]}"
fi

stamp="$VENV/.vitjax-requirements.sha256"
want="$(sha256sum "$REQ" | cut -d' ' -f1)"
if [ -x "$VENV/bin/python" ] && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ]; then
  echo "setup.sh: $VENV is up to date"
else
  echo "setup.sh: creating $VENV and installing $REQ (a few minutes)"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$REQ"
  echo "$want" > "$stamp"
fi

"$VENV/bin/python" "$HERE/server.py" --selftest
