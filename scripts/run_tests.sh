#!/usr/bin/env bash
# The project's test command (README, .ci/run): bootstrap, then the whole suite.
# Extra arguments go to pytest (e.g. scripts/run_tests.sh -k tree).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/bootstrap.sh"
# shellcheck disable=SC1091
. "$ROOT/scripts/env.sh"
cd "$ROOT"
# One pytest-xdist worker a core, at most four, each drawing its DDS domains from a
# block of its own (test/ros/ros_harness.py); the ROS tests that bring up a graph all
# go to one of them, one at a time (test/ros/conftest.py). ITRS_TEST_WORKERS=0: all in
# this process.
workers="${ITRS_TEST_WORKERS:-$(nproc)}"
[ "$workers" -le 4 ] || workers=4
exec timeout --kill-after=30 1500 python -m pytest -n "$workers" --dist loadgroup "$@"
