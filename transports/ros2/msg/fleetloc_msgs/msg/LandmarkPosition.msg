# Known position of a landmark in the fleet's reference frame (a surveyed map): fleetloc kind
# "landmark_position". The sender is whoever publishes the map, e.g. /map/fleetloc/landmark_position.
# Model: p_landmark = (x_m, y_m) + n, n ~ N(0, covariance).

# stamp: time of validity; frame_id: the reference frame (informational)
std_msgs/Header header
# id of the landmark, ^[A-Za-z0-9_-]{1,64}$
string landmark
# the landmark's position in the reference frame [m]
float64 x_m
float64 y_m
# 2x2 covariance of (x, y), row-major [m^2], symmetric positive definite
float64[4] covariance
