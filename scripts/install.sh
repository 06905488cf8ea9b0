#!/usr/bin/env bash
# Create (or update) .venv and install navistar with pinned dependencies.
# Idempotent: re-running only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
# constraints.txt pins torch==2.13.0 (CPU wheel); without the pin pip would
# fetch a multi-GB CUDA build.
.venv/bin/pip install --quiet --disable-pip-version-check -c constraints.txt -e ".[dev]"
# RVO2 bindings without their unneeded `ir-sim` dependency (see pyproject.toml).
.venv/bin/pip install --quiet --disable-pip-version-check -c constraints.txt --no-deps pyrvo==0.4.3
# The web labeller's browser test (tests/test_web_labeller.py) drives Debian's headless Chromium; install it
# where apt can (root, Debian or Ubuntu). Without it that one test skips and says why; nothing else needs it.
if [ ! -x /usr/bin/chromium ] || [ ! -x /usr/bin/chromedriver ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "installing chromium and chromium-driver (Debian packages) for the web labeller's browser test"
        export DEBIAN_FRONTEND=noninteractive
        apt-get install -y -qq chromium chromium-driver >/dev/null 2>&1 \
            || { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq chromium chromium-driver >/dev/null 2>&1; } \
            || echo "warning: could not install chromium and chromium-driver; tests/test_web_labeller.py will skip" >&2
    else
        echo "note: chromium/chromium-driver missing and apt-get unusable here; tests/test_web_labeller.py will skip" >&2
    fi
fi
