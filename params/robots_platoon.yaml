# Section 5: three Zumo 32U4 robots 0.3 m apart follow a target speed around the 1.10 m ring
# for 10 laps, commanded every 80 ms (Cth = 5). Robots run in real time: no /clock.
robot_bridge_node:
  ros__parameters:
    robot_addresses: ["127.0.0.1:47001", "127.0.0.1:47002", "127.0.0.1:47003"]
    robot_start_m: [0.6, 0.3, 0.0]
    control_period_s: 0.08
    residual_enabled: false
    reference:
      target_speed_mps: 0.3
      acceleration_mps2: 0.2
      laps: 10.0
      leader_gap_m: 0.3
platoon_mpc_node:
  ros__parameters:
    horizon: 5
    # The robots answer a duty change within a few tens of ms; one control period lags it.
    tau_s: [0.08]
    weights:
      position: 0.1
      speed: 1.0
      acceleration: 0.1
      control_change: 0.1
    gap_min_m: 0.05
    gap_max_m: 1.0
    speed_min_mps: -0.5
    speed_max_mps: 1.0
    accel_min_mps2: -5.0
    accel_max_mps2: 5.0
residual_learner_node:
  ros__parameters:
    output: residual
    retrain_every_steps: 5
    window: last
    window_samples: 400
    residual_bound_mps: 0.3
    min_samples: 20
