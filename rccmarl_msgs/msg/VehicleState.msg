# State of one agent vehicle at one simulation tick.
# Published by sim_node on /vehicle_<id>/state, once per tick, beside camera/image_raw.
std_msgs/Header header           # stamp: simulation time of the tick; frame_id: world frame

uint32 vehicle_id                # 1-based agent id
uint32 episode                   # episode counter of the simulator (0-based)
uint32 tick                      # tick inside the episode (0 = just after reset)

# The paper's 5 numeric policy features, in the policy's input order
float32 throttle                 # last applied throttle command, [0, 1]
float32 velocity_mps             # forward speed, m/s
float32 steer                    # last applied steer command, [-1, 1], positive = left
float32 center_offset_m          # signed distance to the route's lane centre, m, positive = left
float32 heading_error_rad        # heading minus route (waypoint) direction, rad, in [-pi, pi]

# Pose in the world frame
float64 x_m
float64 y_m
float64 yaw_rad                  # counter-clockwise from +x
float32 length_m                 # vehicle body length
float32 width_m                  # vehicle body width

# Goal
float64 goal_x_m
float64 goal_y_m
float32 distance_to_goal_m       # remaining distance along the route, m
float32 route_progress           # fraction of the route completed, [0, 1]

# Status of the vehicle; once done it stays done until the next episode
uint8 STATUS_ACTIVE=0
uint8 STATUS_GOAL=1
uint8 STATUS_COLLISION_VEHICLE=2
uint8 STATUS_COLLISION_OTHER=3
uint8 STATUS_OFF_ROUTE=4         # deviation or angle limit exceeded
uint8 STATUS_TIME_LIMIT=5
uint8 status
bool done
uint8[] auth_tag                 # HMAC-SHA256 of the fields above by the sim (rccmarl_common.auth); empty = unsigned
