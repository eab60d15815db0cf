"""Pure simulation core of sim_node: no rclpy, no message modules.

Modules: ``config`` (SimConfig), ``errors`` (SimError), ``layout`` (junction geometry, routes,
spawn areas, static obstacles), ``vehicle`` (kinematic bicycle model), ``world`` (pybullet
collision world), ``render`` (numpy/OpenCV camera renderer), ``reward`` (eq. 36-39), ``risk``
(eq. 8, 9, 15), ``autopilot`` (rule-based driver), ``env`` (IntersectionEnv, the API) and
``birdseye`` (the top-down view of an episode, for videos and the PettingZoo render).
"""
