#!/usr/bin/env bash
# Install into .venv, then run the test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")"
./setup-venv.sh
.venv/bin/python -m pytest "$@"
