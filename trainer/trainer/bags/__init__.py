"""Bags: the rosbag2 MCAP format of the live system (bagio), episodes as arrays (schema), bags to
training rows (dataset), and bag repair. Pure: no rclpy."""
