# Reproduces the paper's published reference implementation (see README, "Fidelity").
# With controller physics, seed 1 and IDM_trajectory_1.csv this gives Table 2's Physics rows.
sim_node:
  ros__parameters:
    sim:
      # The reference code loops T - N = 300 - 5 steps.
      steps: 295
      preview_steps: 5
      seed: 1
platoon_mpc_node:
  ros__parameters:
    horizon: 5
    weights:
      position: 0.1
      speed: 1.0
      acceleration: 0.1
      control_change: 0.1
    # q4 * (sum of all increments)^2, not the paper's sum of squares.
    control_change_cost: square_of_sum
    # u_prev is the previous actual (disturbed) actuator speed.
    previous_input: actuator_speed
    # Only x[1..N-1] are predicted; the last input enters the control-change term alone.
    constrain_terminal_state: false
