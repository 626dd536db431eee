# Section 5: three Zumo 32U4 robots 0.3 m apart follow a target speed around the 1.10 m ring
# for 10 laps, commanded every 80 ms (Cth = 5). Robots run in real time: no /clock.
robot_bridge_node:
  ros__parameters:
    robot_addresses: ["127.0.0.1:47001", "127.0.0.1:47002", "127.0.0.1:47003"]
    robot_start_m: [0.6, 0.3, 0.0]
    # Real robots need their keys (`platoon security create-robot-key FILE`, the same file
    # in each robot), paths relative to where the bridge runs; `platoon run --emulator`
    # gives the emulated robots throw-away keys.
    # link:
    #   key_files: [keys/robot1.key, keys/robot2.key, keys/robot3.key]
    control_period_s: 0.08
    residual:
      enabled: false
    reference:
      target_speed_mps: 0.3
      acceleration_mps2: 0.2
      laps: 10.0
      leader_gap_m: 0.3
platoon_mpc_node:
  ros__parameters:
    horizon: 5
    # A Zumo settles within about 40 ms of a new duty; the lag model's tau and weights
    # are set for a steady loop at 80 ms (with tau 0.08 s and control_change 0.1 the speed
    # alternates from period to period).
    tau_s: [0.15]
    weights:
      position: 1.0
      speed: 1.0
      acceleration: 0.1
      control_change: 1.0
    gap_min_m: 0.05
    gap_max_m: 1.0
    speed_min_mps: -0.5
    speed_max_mps: 1.0
    accel_min_mps2: -5.0
    accel_max_mps2: 5.0
    # The per-vehicle laws (`--controller acc`, `cacc`, `path_cacc`, `consensus`) on the
    # ring: the reference's 0.3 m at 0.3 m/s as 0.15 m + 0.5 s, and their speed commands
    # through the robots' own lag rather than the MPC's tau (with 0.15 s ACC's and the
    # consensus law's commands overshoot from period to period).
    law_tau_s: 0.03
    acc:
      time_gap_s: 0.5
      standstill_m: 0.15
    cacc:
      time_gap_s: 0.5
      standstill_m: 0.15
    path_cacc:
      time_gap_s: 0.5
      standstill_m: 0.15
    consensus:
      time_gap_s: 0.5
      standstill_m: 0.15
residual_learner_node:
  ros__parameters:
    output: residual
    retrain_every_steps: 5
    window: last
    # The last 50 steps of 3 robots (4 s): a disturbance is learned within seconds.
    window_samples: 150
    residual_bound_mps: 0.3
    min_samples: 20
    net:
      # Cruising at 0.3 m/s the inputs vary by millimetres per second; without a floor a
      # small departure is far outside the samples and the correction runs away.
      min_input_std: 0.05
