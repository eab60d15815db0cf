"""Reporting: the in-process evaluation (the paper's tables and figures) and episode videos. Pure:
no rclpy."""
