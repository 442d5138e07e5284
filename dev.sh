#!/usr/bin/env bash
# One-stop set-up and entry point: `bash dev.sh demo` runs the main job, `bash dev.sh test` the tests.
# On a fresh Debian machine (Python 3.11, root) it installs the apt packages for offscreen EGL
# rendering and python3-venv where missing (and chromium, for the viewer's browser test, with `test`),
# creates .venv and installs the package with its test extra.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
VENV="${RAEM_VENV:-.venv}"
PYTHON="${PYTHON:-python3}"
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"

apt_install() {
  # Install the Debian packages that are missing (only where apt-get exists and we are root).
  local missing=()
  for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
  [ ${#missing[@]} -eq 0 ] && return 0
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "dev.sh: installing ${missing[*]} with apt-get" >&2
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
  else
    echo "dev.sh: missing system packages ${missing[*]}; install them (root and apt-get needed)" >&2
    return 1
  fi
}

setup() {
  if command -v dpkg >/dev/null 2>&1; then
    apt_install libegl1 libegl-mesa0 libgl1-mesa-dri
  fi
  local stamp="$VENV/.raem-installed"
  if [ ! -x "$VENV/bin/python" ]; then
    if ! "$PYTHON" -m venv "$VENV" 2>/dev/null; then
      rm -rf "$VENV"
      apt_install python3-venv
      "$PYTHON" -m venv "$VENV"
    fi
  fi
  if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    "$VENV/bin/python" -m pip install -q --upgrade pip
    "$VENV/bin/python" -m pip install -q -e ".[test]"
    touch "$stamp"
  fi
}

cmd="${1:-}"
shift || true
case "$cmd" in
  setup) setup ;;
  demo) setup; exec "$VENV/bin/raem" demo "$@" ;;
  # one pytest worker per core (RAEM_TEST_WORKERS to change it, 0 for none); a test file stays on one
  # worker, so its module fixtures and compiled shapes are made once
  test) setup; command -v dpkg >/dev/null 2>&1 && apt_install chromium; exec "$VENV/bin/python" -m pytest -n "${RAEM_TEST_WORKERS:-auto}" --dist loadfile "$@" ;;
  lint) setup; exec "$VENV/bin/ruff" check . "$@" ;;
  bench) setup; for b in benchmarks/bench_*.py; do "$VENV/bin/python" "$b" "$@"; done ;;
  *) echo "usage: bash dev.sh {demo|test|lint|setup|bench} [args...]" >&2; exit 2 ;;
esac
