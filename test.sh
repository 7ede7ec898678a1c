#!/usr/bin/env bash
# Run the test suite: ./test.sh [pytest arguments], e.g. ./test.sh -k packaging -x
# The first call installs the suite into .venv/ (about a minute), see tools/ensure_venv.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$ROOT"
tools/ensure_venv.sh

# The ROS wheels do not set AMENT_PREFIX_PATH. rclpy runs without it, but ament_index
# (package share folders, message definitions under .venv/share, `ros2`-style lookups)
# needs it. A sourced ROS installation stays reachable behind the venv.
export AMENT_PREFIX_PATH="$ROOT/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
# Same numbers on every machine, and no thread oversubscription on 2 cores.
export OPENBLAS_NUM_THREADS=1
# DDS discovery stays on this machine.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST

# The whole suite unless a test path is given (./test.sh tests/model -x runs that folder).
targets=(tests)
for arg in "$@"; do
    if [[ "$arg" == tests* ]]; then targets=(); break; fi
done
exec .venv/bin/python -m pytest "${targets[@]}" -q --durations=15 "$@"
