"""Runs through the live ROS system: evaluation, collection and the action-deviation replay, each
starting the nodes with ros2 run."""
