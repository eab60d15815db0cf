"""Learning: configs, the losses of the four methods, the PPO update, the training loop (single
process or torch.distributed), learning curves and shipping. Pure: no rclpy."""
