"""The simulated world: town layouts and their generator, the lane graph and planner, the scooter,
physics, and the path-image renderer."""
