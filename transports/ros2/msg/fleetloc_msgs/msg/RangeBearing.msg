# Range and bearing from the observer to a robot or a landmark (a camera): fleetloc kind
# "range_bearing". The observer is the robot whose namespace the topic is under
# (/<robot>/fleetloc/range_bearing). Model, q the target in the observer's body frame:
# bearing_rad = atan2(q_y, q_x) + n_b, range_m = |q| + n_r, independent Gaussian noises.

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
# bearing, counter-clockwise from the body x axis [rad]
float64 bearing_rad
# standard deviation of range_m [m], > 0
float64 sigma_range_m
# standard deviation of bearing_rad [rad], > 0
float64 sigma_bearing_rad
