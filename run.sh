#!/usr/bin/env bash
# The main job: install into .venv, then run the emulated arm with its default settings
# (hil up: paper-robot scenario, force task, scheme E at 450 msg/s, 5 s, results in runs/latest).
# Extra arguments go to hil up, e.g. ./run.sh --scheme B --rate 1000
set -euo pipefail
cd "$(dirname "$0")"
./setup-venv.sh
exec .venv/bin/hil up "$@"
