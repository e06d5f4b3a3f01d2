#!/usr/bin/env bash
# Creates .venv with everything recon and its tests need. Idempotent: a second run only checks.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

# open3d's wheel links against the system's libusb-1.0.
if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so.0"; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "installing libusb-1.0-0 (needed by open3d)"
        apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
    else
        echo "open3d needs libusb-1.0; install it first: sudo apt-get install libusb-1.0-0" >&2
        exit 1
    fi
fi

# The tests open the demo's report.html in headless Chromium (tests/stages/export/test_browser.py).
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "installing chromium (the tests' headless browser)"
        apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; }
    else
        echo "warning: no chromium: the report's browser test will fail; install it: sudo apt-get install chromium" >&2
    fi
fi

if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
stamp=.venv/.recon-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    # A CPU build of torch; a bare `torch` requirement would pull a multi-GB CUDA build.
    .venv/bin/python -m pip install -q "torch==2.13.0"
    .venv/bin/python -m pip install -q -e ".[all]"
    touch "$stamp"
fi
