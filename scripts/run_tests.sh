#!/usr/bin/env bash
# The project's test command (README, .ci/run): bootstrap, then the whole suite.
# Extra arguments go to pytest (e.g. scripts/run_tests.sh -k tree).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/bootstrap.sh"
# shellcheck disable=SC1091
. "$ROOT/scripts/env.sh"
cd "$ROOT"
exec timeout --kill-after=30 1500 python -m pytest "$@"
