#!/usr/bin/env bash
# One entry point for a fresh machine (Debian 12, Python 3.11):
#   bash tools/bootstrap.sh demo   -> set up .venv, fit and render the bundled sample (DDA | Q-Net | error, a table)
#   bash tools/bootstrap.sh test   -> set up .venv, run the whole test suite
#   bash tools/bootstrap.sh setup  -> only set up .venv
# Safe to run again: the virtual environment is reused and pip only runs when
# requirements.txt changed.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
VENV="$ROOT/.venv"

ensure_venv() {
  if [ ! -x "$VENV/bin/python" ]; then
    if ! "$PY" -m venv "$VENV" 2>/dev/null; then
      # Debian's python3 ships venv without ensurepip; python3-venv provides it.
      rm -rf "$VENV"
      if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
        "$PY" -m venv "$VENV"
      else
        echo "error: '$PY -m venv' failed; install python3-venv (sudo apt-get install python3-venv) and run this again." >&2
        exit 2
      fi
    fi
  fi
  local stamp="$VENV/.requirements.sha256"
  local want
  want=$(sha256sum requirements.txt | cut -d' ' -f1)
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null 2>&1 || true
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r requirements.txt
    echo "$want" > "$stamp"
  fi
}

cmd=${1:-demo}
shift || true
ensure_venv
case "$cmd" in
  setup)
    ;;
  demo)
    # the demo itself is `python -m qnet_addon demo` (qnet_addon/demo.py): fit, render, picture, table
    "$VENV/bin/python" -m qnet_addon demo "$@"
    ;;
  test)
    "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests "$@"
    ;;
  *)
    echo "usage: bash tools/bootstrap.sh [demo|test|setup]" >&2
    exit 2
    ;;
esac
