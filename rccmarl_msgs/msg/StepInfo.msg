# Per-tick summary of the simulation, on /sim/step_info.
# Arrays are indexed like vehicle_ids. Published after the tick's observations.
std_msgs/Header header           # stamp: simulation time of the tick

uint32 episode
uint32 tick
string scenario                  # "S1" or "S2"
uint32 geometry                  # junction geometry index of the episode
int64 seed                       # seed of the episode

uint32[] vehicle_ids
float32[] reward                 # reward of the transition that led into this tick (eq. 36)
bool[] done
uint8[] status                   # VehicleState.STATUS_* per vehicle
float32[] p_tot                  # per-agent total risk at this tick (eq. 9), [0, 1]
float32[] credit                 # per-agent credit (eq. 15)
float32[] pairwise_risk          # row-major N x N matrix of P_risk (eq. 8), zero diagonal
float32 p_tot_system             # system risk: 1 - prod over all pairs (1 - P_risk)
bool[] control_timed_out         # vehicle braked because its control did not arrive in time
bool episode_done
# Fault and intruder bookkeeping (added in schema v2; bags without them read as all false/0)
bool[] unresponsive              # missed control_miss_limit ticks in a row: braked, not awaited
bool[] neighbours_timed_out      # its control of the last tick acted without a live neighbour
uint32[] foreign_writers         # writers on /vehicle_k/control that are not the system's own
uint32[] rejected_controls       # controls of vehicle k rejected so far this episode
