# Range from the observer to a robot or a landmark (a UWB radio): fleetloc kind "range".
# The observer is the robot whose namespace the topic is under (/<robot>/fleetloc/range).
# Model: range_m = |t_target - t_observer| + n, n ~ N(0, sigma_m^2).

uint8 TARGET_ROBOT=0
uint8 TARGET_LANDMARK=1

# stamp: time of validity; frame_id: the observer's body frame (informational)
std_msgs/Header header
# id of the robot or landmark measured, ^[A-Za-z0-9_-]{1,64}$
string target
# TARGET_ROBOT or TARGET_LANDMARK
uint8 target_kind
# measured range [m], >= 0
float64 range_m
# standard deviation of range_m [m], > 0
float64 sigma_m
