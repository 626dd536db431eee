# Measured state of one follower vehicle at one control step.

# Vehicle id: 1 is the first follower behind the leader.
uint32 id
# Position along the road or track [m].
float64 position_m
# Speed [m/s].
float64 speed_mps
# Acceleration [m/s^2].
float64 acceleration_mps2
# Speed the actuator actually produced during the previous step [m/s].
float64 actuator_speed_mps
# Speed command applied during the previous step (physics command + residual) [m/s].
float64 applied_command_mps
# Residual part of that command (0 without a residual learner) [m/s].
float64 residual_mps
# Measured distance to the vehicle ahead, rear to front (the robots' infrared sensor) [m];
# NaN when not measured or nothing is in range.
float64 gap_ahead_m
# True when the plant's braking rule lowered the command of the previous step to keep the
# gap to the vehicle ahead (applied_command_mps is the lowered one).
bool safety_braked
# True when this vehicle's measurement is not current (a robot that disconnected), or is the
# one the previous state carried (nothing newer came over the link).
bool stale
# When this state was measured: the header's stamp, or earlier where it came over a link
# with delay or loss. Zero on a state that is not stale: not given, taken as the header's
# stamp.
builtin_interfaces/Time measured
