# States of all controlled followers at control step `step`.

std_msgs/Header header
# Control step index k (0 at the start of a run).
uint64 step
# Followers in platoon order (vehicle ids 1..I).
VehicleState[] vehicles
