"""Rollout: the in-process multi-agent tick (step) and the collector that writes episodes and bags.
Pure: no rclpy."""
