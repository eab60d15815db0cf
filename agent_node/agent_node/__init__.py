"""Agent node running the universal shared policy, and the policy model itself."""
