# SE(2) pose of another robot in the observer's body frame, obs_T_target: fleetloc kind
# "relative_pose". The observer is the robot whose namespace the topic is under
# (/<robot>/fleetloc/relative_pose). Model: obs_T_target = T_obs^-1 T_target (+) n, n ~ N(0, covariance)
# in GTSAM Pose2 tangent coordinates (x, y, theta).

# stamp: time of validity; frame_id: the observer's body frame (informational)
std_msgs/Header header
# id of the robot measured, ^[A-Za-z0-9_-]{1,64}$
string target
# the target's position in the observer's body frame [m]
float64 x_m
float64 y_m
# the target's heading relative to the observer's [rad]
float64 theta_rad
# 3x3 covariance of (x [m], y [m], theta [rad]), row-major [m^2, m rad, rad^2], symmetric positive definite
float64[9] covariance
