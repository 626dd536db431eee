# Reference trajectory of one vehicle over a preview window, one entry per control step.

# Vehicle id: 0 is the leader, 1..I the followers.
uint32 id
# Reference positions [m].
float64[] position_m
# Reference speeds [m/s].
float64[] speed_mps
# Reference accelerations [m/s^2].
float64[] acceleration_mps2
