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
# Length of the closed track the platoon drives around [m] (the robots' ring): ahead of the
# first follower is then the last one, this much further on, and the leader is a reference
# only. 0 on an open road, where the leader is ahead of the first follower.
float64 ring_length_m
# Length of a vehicle [m]: positions are fronts, so a follower whose front is this close to
# the front of the vehicle ahead touches it. 0 for point masses, as the paper's.
float64 vehicle_length_m
