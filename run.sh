#!/usr/bin/env bash
# The main job: install into .venv, then run the emulated arm with the default settings.
# Extra arguments go to the command, e.g. ./run.sh --scheme B --rate 450
set -euo pipefail
cd "$(dirname "$0")"
./setup-venv.sh
.venv/bin/hil sim --task force --scheme B --rate 130 "$@"
.venv/bin/hil sim --task force --scheme E --rate 130 "$@"
