# Learned residual speed correction for all followers at control step `step`.

std_msgs/Header header
# Control step index this correction is for.
uint64 step
# Residual added to the physics command, per follower in platoon order [m/s].
float64[] residual_mps
# Version of the model that produced it (0: no model yet, residual is zero).
uint64 model_version
