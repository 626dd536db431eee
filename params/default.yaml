# The paper's equations (12)-(28) with the values of its section 4.1.
/**:
  ros__parameters:
    use_sim_time: true
sim_node:
  ros__parameters:
    scenario:
      # Empty: the built-in IDM scenario (equations 30-31, Table 1).
      reference_csv: ""
      initial_gap_m: 20.0
    sim:
      tau_s: [0.15]
      error_model:
        kind: quadratic
      seed: 1
platoon_mpc_node:
  ros__parameters:
    horizon: 5
    tau_s: [0.15]
    weights:
      position: 0.1
      speed: 1.0
      acceleration: 0.1
      control_change: 0.1
    control_change_cost: sum_of_squares
    previous_input: physics_command
    constrain_terminal_state: true
    gap_min_m: 5.0
    gap_max_m: 80.0
    speed_min_mps: 5.0
    speed_max_mps: 50.0
    accel_min_mps2: -5.0
    accel_max_mps2: 5.0
residual_learner_node:
  ros__parameters:
    # residual: PERL; command: the NN baseline (no physics prior).
    output: residual
    # Cth: retrain every 5 steps, as the paper's Table 3 has it (0.5 s in simulation).
    retrain_every_steps: 5
    window: last
    window_samples: 400
    warm_start: false
    swap_delay_steps: 1
    residual_bound_mps: 5.0
    min_samples: 20
    seed: 1
    net:
      hidden_layers: [64]
      learning_rate: 0.001
      beta1: 0.9
      beta2: 0.999
      # 25 passes per retrain (Table 3: 100): at Cth = 5 the same training per second as
      # 100 at Cth = 20, and PERL within 1.4x the oracle's CAE_p (README, "Controllers").
      epochs: 25
      batch_size: 32
      validation_split: 0.2
      standardize: true
