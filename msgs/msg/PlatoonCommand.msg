# Physics (MPC) speed commands for all followers at control step `step`.

uint8 STATUS_SOLVED=0
uint8 STATUS_ALMOST_SOLVED=1
uint8 STATUS_MAX_ITERATIONS=2
uint8 STATUS_INFEASIBLE=3
uint8 STATUS_NUMERICAL_ERROR=4
uint8 STATUS_INVALID_INPUT=5
# The hard problem was infeasible; solved with its speed and gap bounds made soft.
uint8 STATUS_RELAXED=6

std_msgs/Header header
# Control step index this command is for.
uint64 step
# Speed command per follower, in platoon order [m/s].
float64[] speed_command_mps
# Solver outcome, one of the STATUS_* constants.
uint8 solver_status
# Interior-point iterations used.
uint32 iterations
# Wall time of the solve [s].
float64 solve_time_s
# True when the commands are the fallback (the solve failed or the input was invalid).
bool fallback
# Per follower, in platoon order: true where the command brakes at the MPC's deceleration
# limit a_min (through its lag model, (dt/tau)(u - v) = a_min), solved, relaxed or fallback.
# There the plant applies a learned residual only where it lowers the command: no learned
# correction weakens braking the MPC needs. Empty: false for all.
bool[] full_braking
# Per follower, in platoon order: true where the command brakes harder than a_min (at most
# at the MPC's emergency deceleration), because braking at a_min could no longer keep the
# gap to the vehicle ahead. Empty: false for all.
bool[] emergency_braking
# The whole planned input sequence [m/s], follower by follower in platoon order (the same
# number of entries each), the first of each for step plan_step: a vehicle whose newer
# command is late or lost executes the entry of the current step, and brakes to a stop when
# the plan runs out. Empty: no plan; the vehicle holds speed_command_mps.
float64[] plan_mps
# Step of each follower's first plan entry (after step where the planner plans ahead over
# a known command latency).
uint64 plan_step
