"""ROS 2 nodes of the trainer package: the bag recorder and player."""
