#!/usr/bin/env bash
# The main job (`make demo`): one full multi-node episode with the default policy, recorded.
#
# It does exactly what a user does by hand in five terminals (see README.md):
#   ros2 run trainer record --ros-args -p output:=bags/<name>
#   ros2 run sim_node sim --ros-args -p scenario:=S1 -p mode:=lockstep
#   ros2 run agent_node agent --ros-args -r __ns:=/vehicle_k -p vehicle_id:=k   (k = 1, 2, 3)
# then prints each agent's outcome, return and risk, and the bag's path.
# Needs `source ros_ws/env.sh`. Options through the environment: SCENARIO (S1), SEED (0),
# MAX_TICKS (300), CHECKPOINT (the shipped default policy), DEMO_BAGS (the folder the bag goes
# into, relative to the current directory; default: the checkout's bags/).
# `bash scripts/demo.sh --dry-run` prints the commands it would start and exits.
set -euo pipefail

: "${SCENARIO:=S1}" "${SEED:=0}" "${MAX_TICKS:=300}" "${CHECKPOINT:=}"
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
: "${DEMO_BAGS:=$repo/bags}"
dry_run=0
case "${1:-}" in
  --dry-run) dry_run=1 ;;
  "") ;;
  *) echo "demo: unknown argument '$1' (the only one is --dry-run)" >&2; exit 2 ;;
esac
if [ "$dry_run" = 0 ]; then
  command -v ros2 >/dev/null || { echo "demo: run inside 'source ros_ws/env.sh'" >&2; exit 1; }
fi
# the network rule: loopback only, and a domain of its own so it never meets other runs
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${DEMO_DOMAIN_ID:-$(( $$ % 90 + 10 ))}"

name="demo_${SCENARIO}_$(date +%Y%m%d_%H%M%S)"
bag="${DEMO_BAGS%/}/$name"
record_cmd=(ros2 run trainer record --ros-args -p output:="$bag" -p discovery_period_s:=0.1)
sim_cmd=(ros2 run sim_node sim --ros-args -p scenario:="$SCENARIO" -p seed:="$SEED"
         -p mode:=lockstep -p max_ticks:="$MAX_TICKS" -p episodes:=1 -p settle_s:=1.0
         -p step_info_subscribers:=1)
agent_cmd() {  # agent_cmd K: the command line of vehicle K's agent
  agent=(ros2 run agent_node agent --ros-args -r __ns:=/vehicle_"$1" -p vehicle_id:="$1"
         ${CHECKPOINT:+-p checkpoint:="$CHECKPOINT"})
}
if [ "$dry_run" = 1 ]; then
  echo "ROS_DOMAIN_ID=$ROS_DOMAIN_ID"
  printf '%q ' "${record_cmd[@]}"; echo
  printf '%q ' "${sim_cmd[@]}"; echo
  for k in 1 2 3; do agent_cmd "$k"; printf '%q ' "${agent[@]}"; echo; done
  echo "bag: $bag"
  exit 0
fi
mkdir -p "$DEMO_BAGS"
logs="$(mktemp -d "${TMPDIR:-/tmp}/rccmarl_demo.XXXXXX")"
pids=()
cleanup() {
  # SIGTERM, not SIGINT: background jobs of a script start with SIGINT ignored
  for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$pid" 2>/dev/null || true
  done
}
trap cleanup EXIT

wait_log() {  # wait_log FILE REGEX SECONDS
  for _ in $(seq $(( $3 * 10 ))); do grep -qE "$2" "$1" 2>/dev/null && return 0; sleep 0.1; done
  echo "demo: timed out waiting for '$2' in $1:" >&2; tail -20 "$1" >&2; return 1
}

echo "== rccmarl demo: $SCENARIO, seed $SEED, ROS_DOMAIN_ID=$ROS_DOMAIN_ID, logs in $logs"
"${record_cmd[@]}" > "$logs/record.log" 2>&1 &
pids+=($!)
wait_log "$logs/record.log" "recording into" 30

"${sim_cmd[@]}" > "$logs/sim.log" 2>&1 &
sim_pid=$!
wait_log "$logs/record.log" "recording /vehicle_3/camera/image_raw" 30

for k in 1 2 3; do
  agent_cmd "$k"
  "${agent[@]}" > "$logs/agent$k.log" 2>&1 &
  pids+=($!)
done

status=0
wait "$sim_pid" || status=$?
if [ "$status" != 0 ]; then
  echo "demo: the simulator failed (exit $status):" >&2; tail -30 "$logs/sim.log" >&2; exit 1
fi
sleep 0.5   # let the recorder take the last tick's messages
cleanup
trap - EXIT

echo
echo "== episode summary (sim_node)"
sed -n '/finished after/,/vehicle 3: outcome/p' "$logs/sim.log" | sed 's/^\[INFO\] \[[0-9.]*\] \[sim\]: //'
grep -h "ticks/s wall time" "$logs/sim.log" | sed 's/^.*\]: /  /'
echo
echo "== agents"
for k in 1 2 3; do grep -h "stopping:" "$logs/agent$k.log" | sed "s/^.*\]: /  vehicle $k: /"; done
echo
echo "== recorder"
sed -n '/^recorded /,$p' "$logs/record.log" | sed 's/^/  /'
echo
echo "bag: $bag"
