"""The simulation: B worlds of N drones on the (B, N, ...) arrays (world, physics, sensing, neighbours),
the metrics, observations and rewards, the core that steps them, and the one declaration of every
setting."""
