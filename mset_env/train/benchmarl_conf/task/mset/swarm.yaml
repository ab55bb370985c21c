# M-SET's random 3x3 maps with 16 drones, the whole mission, in the size-free observation (the 9
# nearest cells, the 4 nearest drones): the swarm-scale recipe's largest swarm.
mission: mset-random3x3
n_drones: 16
max_cycles: 420
action_repeat: 10
mission_seeds: [0, 1000]
env:
  task: mission
  waypoint_control: safe
  reward_mode: individual
  observation: local
