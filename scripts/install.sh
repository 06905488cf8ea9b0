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
