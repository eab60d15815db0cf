# The surrounding (autopilot) traffic in the world at one tick, on /sim/traffic.
# Published by sim_node every tick, before /sim/step_info; S1 has no traffic (empty arrays).
# Only vehicles in the world (spawned, not done) are listed; arrays are indexed alike.
std_msgs/Header header           # stamp: simulation time of the tick; frame_id: world frame

uint32 episode
uint32 tick

uint32[] vehicle_ids             # 101..107
float64[] x_m                    # body centre in the world frame
float64[] y_m
float32[] yaw_rad                # counter-clockwise from +x
float32[] speed_mps
float32 length_m                 # body size (every vehicle alike)
float32 width_m
