# Bearing from the observer to a robot or a landmark in the observer's body frame: fleetloc kind
# "bearing". The observer is the robot whose namespace the topic is under (/<robot>/fleetloc/bearing).
# Model: bearing_rad = atan2(q_y, q_x) + n, q the target in the observer's frame, n ~ N(0, sigma_rad^2).

uint8 TARGET_ROBOT=0
uint8 TARGET_LANDMARK=1

# stamp: time of validity; frame_id: the observer's body frame (informational)
std_msgs/Header header
# id of the robot or landmark measured, ^[A-Za-z0-9_-]{1,64}$
string target
# TARGET_ROBOT or TARGET_LANDMARK
uint8 target_kind
# bearing, counter-clockwise from the body x axis [rad]
float64 bearing_rad
# standard deviation of bearing_rad [rad], > 0
float64 sigma_rad
