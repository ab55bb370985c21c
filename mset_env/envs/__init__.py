"""The environments over the simulation: the PettingZoo parallel env, the central single-agent env,
the multi-agent and central vector envs, their batches of worlds (in process or over worker
processes), rendering, and the registered ids."""
