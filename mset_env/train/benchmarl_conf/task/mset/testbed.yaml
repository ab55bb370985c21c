# The lab's 2x3 screen with 4 drones, the whole mission (take off, sense, come back and land within
# the battery), as the SB3 testbed recipe flies it: waypoint actions (velocity ones for continuous
# algorithms) held for 10 world steps (one decision per second), individual rewards, a new map from
# mission seeds 0..999 every episode (1000-1999 are kept for judging).
mission: testbed
n_drones: 4
max_cycles: 420
action_repeat: 10
mission_seeds: [0, 1000]
env:
  task: mission
  waypoint_control: safe
  reward_mode: individual
