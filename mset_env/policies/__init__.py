"""The policy contract and registry shared by the paper's methods and RL agents, weights-only
models, the rollout loop every script shares, and episode traces a flight can replay."""
