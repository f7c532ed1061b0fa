# Position of a robot or a landmark in the observer's body frame: fleetloc kind "relative_position".
# The observer is the robot whose namespace the topic is under (/<robot>/fleetloc/relative_position).
# Model: (x_m, y_m) = R_obs^T (t_target - t_obs) + n, n ~ N(0, covariance).

uint8 TARGET_ROBOT=0
uint8 TARGET_LANDMARK=1

# stamp: time of validity; frame_id: the observer's body frame (informational)
std_msgs/Header header
# id of the robot or landmark measured, ^[A-Za-z0-9_-]{1,64}$
string target
# TARGET_ROBOT or TARGET_LANDMARK
uint8 target_kind
# the target's position in the observer's body frame [m]
float64 x_m
float64 y_m
# 2x2 covariance of (x, y), row-major [m^2], symmetric positive definite
float64[4] covariance
