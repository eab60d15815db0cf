#!/usr/bin/env bash
# The main job (`make demo`): two full multi-node episodes with the default policy, recorded:
# one clean, one with the attacker node on all three cameras (python -m trainer.live.demo).
#
# The clean one is what a user does by hand in five terminals (see README.md):
#   ros2 run trainer record --ros-args -p output:=bags/<name>
#   ros2 run sim_node sim --ros-args -p scenario:=S1 -p mode:=lockstep -p recorders:=1
#   ros2 run agent_node agent --ros-args -r __ns:=/vehicle_k -p vehicle_id:=k   (k = 1, 2, 3)
# the attacked one adds `ros2 run attacker_node attacker --ros-args -p "targets:=[1, 2, 3]"`
# and starts the agents with `-r camera/image_raw:=camera/image_attacked`. It prints each
# agent's outcome, return and risk, how each node stopped, and the bags' paths.
# Needs `source ros_ws/env.sh`. Options through the environment: SCENARIO (S1), SEED (0),
# MAX_TICKS (300), CHECKPOINT (the shipped default policy), ATTACK (1; 0: clean only),
# DEMO_BAGS (the folder the bags go into, relative to the current directory; default: the
# checkout's bags/).
# `bash scripts/demo.sh --dry-run` prints the commands it would start and exits.
#
# The nodes run under the project's process runner (python -m trainer.live.demo, see
# rccmarl_common/processes.py) on the shell's ROS_DOMAIN_ID, claimed with the domain lock so a
# demo never meets a test run; it stops them with SIGINT and reports how each one exited.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
: "${DEMO_BAGS:=$repo/bags}"
export DEMO_BAGS RCCMARL_REPO="${RCCMARL_REPO:-$repo}"
if ! command -v python >/dev/null || ! python -c 'import trainer.live.demo' 2>/dev/null; then
  echo "demo: run inside 'source ros_ws/env.sh' (after 'bash ros_ws/setup.sh')" >&2; exit 1
fi
exec python -m trainer.live.demo "$@"
