"""Training recipes: stable-baselines3 on one machine (``sb3``), RLlib on a Ray cluster (``rllib``)."""
