# Source this file (bash): it puts the project's venv, its colcon install/ and the
# itrs_ros executables on the environment. scripts/bootstrap.sh must have run.
#
# DDS discovery stays on this machine unless the caller chose otherwise: by default
# Fast DDS multicasts out of the network interface.
ITRS_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export ITRS_ROOT
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# A service waits up to 5 s (not 100 ms) for a new caller's reply reader to match before
# it answers, so a loaded machine does not drop the answer (config/fastdds_profiles.xml).
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$ITRS_ROOT/config/fastdds_profiles.xml}"
export VIRTUAL_ENV="$ITRS_ROOT/.venv"
case ":$PATH:" in *":$VIRTUAL_ENV/bin:"*) ;; *) export PATH="$VIRTUAL_ENV/bin:$PATH" ;; esac
case ":${AMENT_PREFIX_PATH:-}:" in
  *":$VIRTUAL_ENV:"*) ;;
  *) export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
# colcon's setup scripts read unset variables; do not let a caller's `set -u` trip them.
_itrs_had_u=0; case "$-" in *u*) _itrs_had_u=1; set +u ;; esac
# shellcheck disable=SC1091
. "$ITRS_ROOT/install/setup.bash"
[ "$_itrs_had_u" = 1 ] && set -u
unset _itrs_had_u
# ros2cli is on no registry here (`ros2 run itrs_ros <name>` needs a ROS install); the
# executables go on PATH.
case ":$PATH:" in
  *":$ITRS_ROOT/install/itrs_ros/lib/itrs_ros:"*) ;;
  *) export PATH="$ITRS_ROOT/install/itrs_ros/lib/itrs_ros:$PATH" ;;
esac
export PYTHONUNBUFFERED=1
