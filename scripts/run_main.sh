#!/usr/bin/env bash
# The project's main job (README): bootstrap, then run the ITRS pipeline.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$ROOT/scripts/bootstrap.sh"
# shellcheck disable=SC1091
. "$ROOT/scripts/env.sh"
cd "$ROOT"
exec python -m itrs_ros.tools.main_job "$@"
