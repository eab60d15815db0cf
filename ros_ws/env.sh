# shellcheck shell=bash
# Source this file to get a shell in which rccmarl's nodes run:
#
#   source ros_ws/env.sh
#
# It activates the workspace's virtual environment, sources the colcon install (and, where one
# is sourced or present, the real ROS 2 Jazzy underneath), puts the project's small `ros2`
# stand-in on PATH only when no real `ros2` command exists, and confines ROS 2 discovery to
# this machine:
#
#   ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST   unless RCCMARL_DISCOVERY_RANGE says otherwise,
#                                             e.g. RCCMARL_DISCOVERY_RANGE=SUBNET for several
#                                             hosts (then also set ROS_STATIC_PEERS as needed)
#   ROS_DOMAIN_ID                             kept if set, else derived from this checkout's
#                                             path, so terminals of one checkout share a domain
#   RCCMARL_AUTH_KEY_FILE                     kept if set, else ros_ws/auth/run.key (created
#                                             with mode 0600 if missing)
#
# Works in bash and zsh, with or without `set -u`.

_rccmarl_src="${BASH_SOURCE[0]:-${(%):-%x}}"
RCCMARL_WS="$(cd "$(dirname "$_rccmarl_src")" && pwd)"
RCCMARL_REPO="$(dirname "$RCCMARL_WS")"
export RCCMARL_WS RCCMARL_REPO
unset _rccmarl_src
# the virtual environment setup.sh made (RCCMARL_VENV as given to setup.sh, if it was)
_rccmarl_venv="${RCCMARL_VENV:-$RCCMARL_WS/.venv}"

if [ ! -x "$_rccmarl_venv/bin/python" ] || [ ! -f "$RCCMARL_WS/install/setup.bash" ]; then
  echo "rccmarl: the workspace is not built yet; run: bash $RCCMARL_WS/setup.sh" >&2
  return 1 2>/dev/null || exit 1
fi

# colcon's and ROS's setup scripts read unset variables: relax `set -u` while sourcing them.
case $- in *u*) _rccmarl_nounset=1; set +u;; *) _rccmarl_nounset=0;; esac

# A real ROS 2 Jazzy: use it (sourced already, or installed at the usual place).
if [ -z "${ROS_DISTRO:-}" ] && [ -f /opt/ros/jazzy/setup.bash ] \
    && [ "$(cat "$_rccmarl_venv/.rccmarl-installed" 2>/dev/null | sed 's/.*-//')" = 1 ]; then
  # shellcheck disable=SC1091
  source /opt/ros/jazzy/setup.bash
fi

# shellcheck disable=SC1091
VIRTUAL_ENV_DISABLE_PROMPT=1 source "$_rccmarl_venv/bin/activate"
if [ -z "${ROS_DISTRO:-}" ]; then
  # PyPI ROS: the wheels' packages live in the venv, which is an ament prefix of its own.
  case ":${AMENT_PREFIX_PATH:-}:" in
    *":$VIRTUAL_ENV:"*) ;;
    *) export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}";;
  esac
fi
# shellcheck disable=SC1091
source "$RCCMARL_WS/install/setup.bash"

if [ "$_rccmarl_nounset" = 1 ]; then set -u; fi
unset _rccmarl_nounset _rccmarl_venv

if ! command -v ros2 >/dev/null 2>&1; then
  export PATH="$RCCMARL_WS/bin:$PATH"
fi

export ROS_AUTOMATIC_DISCOVERY_RANGE="${RCCMARL_DISCOVERY_RANGE:-LOCALHOST}"
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  ROS_DOMAIN_ID=$(( $(printf '%s' "$RCCMARL_REPO" | cksum | cut -d' ' -f1) % 100 + 1 ))
  export ROS_DOMAIN_ID
fi
# Fast DDS runs with its defaults (shared memory + UDP on loopback) but for the writers'
# heartbeat, the participants' announcement period and the UDP receive buffer: each process
# writes its own profile at start (rccmarl_common/fastdds.py) unless
# FASTRTPS_DEFAULT_PROFILES_FILE (the variable Fast DDS 2.14 reads) names one, which is then used
# unchanged. Profiles that changed the shared-memory segment or used UDP only were tried on
# 2026-12-16 and broke the live attack and `ros2 topic hz` tests in CI (docs/architecture.md).
# Message authentication (docs/security.md): the run's key file, made once per checkout unless
# RCCMARL_AUTH_KEY_FILE names another; `ros2 run sim_node keygen --overwrite` makes a new one.
export RCCMARL_AUTH_KEY_FILE="${RCCMARL_AUTH_KEY_FILE:-$RCCMARL_WS/auth/run.key}"
if [ ! -e "$RCCMARL_AUTH_KEY_FILE" ]; then
  python -c 'import sys; from rccmarl_common.auth import create_key_file as c; c(sys.argv[1])' \
    "$RCCMARL_AUTH_KEY_FILE" || echo "rccmarl: could not create $RCCMARL_AUTH_KEY_FILE" >&2
fi
# Unbuffered Python output, so node logs appear as they happen when piped to files.
export PYTHONUNBUFFERED=1
