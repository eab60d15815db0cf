# High-level features of one agent (CNN encoding of its camera image + 5 numeric features),
# shared with neighbours on /vehicle_<id>/features once per tick (mean-field sharing).
std_msgs/Header header           # stamp: simulation time of the observation encoded

uint32 vehicle_id
uint32 episode
uint32 tick

string checkpoint_id             # encoder identity: receivers reject features of another model
float64 x_m                      # sender position, lets receivers order neighbours by distance
float64 y_m
bool done                        # sender's vehicle is done: receivers stop waiting for it
float32[] features               # feature vector, length = model feature_dim
uint8[] auth_tag                 # HMAC-SHA256 of the fields above (rccmarl_common.auth); empty = unsigned
