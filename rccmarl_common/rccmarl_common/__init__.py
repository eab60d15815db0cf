"""Small helpers shared by the ROS shells of rccmarl's nodes (installed with rccmarl_msgs)."""
