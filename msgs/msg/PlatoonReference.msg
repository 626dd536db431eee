# Reference of the whole platoon for steps step, step+1, ..., step+len-1.

std_msgs/Header header
# Control step index of the first entry.
uint64 step
# Control period [s].
float64 dt_s
# Reference of the leader (not controlled; its position bounds the first follower's gap).
VehicleReference leader
# References of the followers in platoon order.
VehicleReference[] followers
