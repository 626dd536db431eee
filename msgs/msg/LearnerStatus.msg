# Outcome of one retrain of the residual learner.

std_msgs/Header header
# Control step at which the retrain was started.
uint64 step
# Version of the model in use after this retrain.
uint64 model_version
# Training samples used.
uint32 samples
# Final training loss (mean squared error) [(m/s)^2].
float64 train_loss
# Validation loss (mean squared error) [(m/s)^2].
float64 validation_loss
# Epochs run.
uint32 epochs
# Wall time of the retrain [s].
float64 train_time_s
# True when the new model replaced the old one.
bool accepted
# Why a model was rejected (empty when accepted).
string reason
