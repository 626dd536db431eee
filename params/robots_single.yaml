# Section 5, stage 1 for one robot: a Zumo 32U4 follows the target speed around the 1.10 m
# ring for 10 laps. Apply after robots_platoon.yaml, which holds the controllers' settings:
#   platoon run --plant robots --params params/robots_platoon.yaml --params params/robots_single.yaml
robot_bridge_node:
  ros__parameters:
    robot_addresses: ["127.0.0.1:47001"]
    robot_start_m: [0.0]
residual_learner_node:
  ros__parameters:
    # The last 50 steps (4 s) of the one robot.
    window_samples: 50
