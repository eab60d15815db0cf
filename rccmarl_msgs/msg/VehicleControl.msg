# Control command of one agent for one tick, on /vehicle_<id>/control.
# In lockstep mode the simulator applies it to the tick named in `tick`.
std_msgs/Header header           # stamp: simulation time of the observation it answers

uint32 vehicle_id
uint32 episode
uint32 tick                      # tick of the observation this command answers

float32 steer                    # [-1, 1], positive = left; maps to the steering limit
float32 throttle                 # [0, 1] pedal: 0 = full brake, 0.5 = coast, 1 = full throttle

# What the policy computed, kept for training from recorded bags
float32[2] raw_action            # policy sample in [0, 1]^2 (steer, throttle) before mapping
float32 log_prob                 # log-density of raw_action under the policy (Beta, nats)
float32 value                    # critic estimate V(s)
float32 safety                   # safety network estimate S(s) (1 - risk, discounted)
bool deterministic               # true: Beta mean was taken; false: sampled

uint8 neighbours_used            # neighbours' feature vectors fused into this decision
bool neighbours_timed_out        # true: acted without some neighbour's features for this tick
string checkpoint_id             # identity of the policy that produced the command
uint8[] auth_tag                 # HMAC-SHA256 of the fields above (rccmarl_common.auth); empty = unsigned
