# One attacked camera frame, on /attacker/report.
std_msgs/Header header           # stamp: simulation time of the attacked frame

uint32 vehicle_id
uint32 episode
uint32 tick

string variant                   # "paper" (eq. 6, eps per step, no projection) or "projected"
string loss                      # attack loss name (e.g. "intent", "eq7", "kl")
float32 eps
float32 step_size                # per-iteration step (eps for "paper")
uint32 iterations

float32 linf                     # L-infinity size of the perturbation, pixel units in [0, 1]
float32 l2                       # L2 size of the perturbation, pixel units in [0, 1]
float32 loss_before
float32 loss_after
float32 steer_clean              # policy mean action on the clean frame, [-1, 1]
float32 steer_attacked
float32 throttle_clean           # [0, 1]
float32 throttle_attacked
float32 duration_ms              # wall time of the attack

uint8 OUTCOME_ATTACKED=0         # perturbed frame published
uint8 OUTCOME_PASSED_LATE=1      # attack not ready in time, clean frame passed on
uint8 OUTCOME_DELAYED=2          # published late, after the deadline
uint8 OUTCOME_PASSED_MALFORMED=3 # frame could not be attacked (bad encoding/size), passed on
uint8 outcome
bool shadow                      # true: published on the shadow topic, agents kept the clean one
