#!/usr/bin/env bash
# One entry point for a fresh machine: installs everything into .venv, then runs the demo or the tests.
#   ./dev.sh demo    install, then start the demo service
#   ./dev.sh test    install, then lint (ruff check) and run the whole test suite
set -euo pipefail
cd "$(dirname "$0")"

need_libusb() { ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; }

install() {
  # open3d links against libusb-1.0 from the system.
  if need_libusb; then
    if [ "$(id -u)" = 0 ]; then
      echo "installing libusb-1.0-0 (needed by open3d)"
      apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
    else
      echo "open3d needs the system library libusb-1.0. Install it first:  sudo apt-get install -y libusb-1.0-0" >&2
      exit 1
    fi
  fi
  if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
    .venv/bin/pip install -q --upgrade pip
  fi
  # torch is pinned in pyproject.toml. For a particular build (CPU-only, or CUDA for a GPU), install it into
  # .venv first (see the comment there); pip keeps a torch that satisfies the pin.
  echo "installing the project into .venv (log: .venv/pip.log)"
  if ! .venv/bin/pip install -q -e '.[dev]' >.venv/pip.log 2>&1; then
    grep -v '^WARNING: Location' .venv/pip.log | tail -30 >&2
    exit 1
  fi
  .venv/bin/python -c "import torch, open3d, onnxruntime, faiss" || { echo "installation is incomplete" >&2; exit 1; }
}

case "${1:-}" in
  demo)
    install
    shift
    exec .venv/bin/vxp serve --demo "$@"
    ;;
  test)
    install
    shift
    # Lint first (the rules: pyproject.toml's [tool.ruff.lint]); a finding fails the run before the tests start.
    .venv/bin/ruff check . || { echo "ruff check found problems (above); fix them first" >&2; exit 1; }
    exec .venv/bin/python -m pytest -n 2 -q "$@"
    ;;
  *)
    echo "usage: ./dev.sh demo|test" >&2
    exit 2
    ;;
esac
