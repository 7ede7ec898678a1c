#!/usr/bin/env bash
# Run the suite's main job: ./run.sh [arguments of `crosshead run`], e.g. ./run.sh --help
# The first call installs the suite into .venv/ (about a minute), see tools/ensure_venv.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
"$ROOT/tools/ensure_venv.sh"

# The ROS wheels do not set AMENT_PREFIX_PATH; ament_index needs it (see test.sh).
export AMENT_PREFIX_PATH="$ROOT/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"

exec "$ROOT/.venv/bin/crosshead" run "$@"
