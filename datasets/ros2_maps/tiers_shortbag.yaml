# Topic map of the TIERS lab's ROS 2 short bag (../shared/data/tiers_ros2_shortbag, its SOURCE.txt:
# 17 s, sqlite3, Foxy era, no embedded definitions). The bag does not say which UWB node rides on
# which robot; this map's assignment was worked out from the data (reproducible with the steps below).
#
# 1. Moving or fixed: a pair's range varies (std 0.15-0.66 m over the 17 s) exactly when it involves
#    node 3 or node 7; the 18 pairs among nodes 1, 2, 4, 5, 6, 8 hold still (std 0.02-0.05 m). Of the
#    mocap bodies only turtlebot1 (1.0 x 2.0 m) and turtlebot3 (0.6 x 1.1 m) move; turtlebot4 (2.6 cm),
#    turtlebot5 and the two chairs stand.
# 2. Which moving node is which: with each of the six still nodes placed by least squares from its
#    ranges to nodes 3 and 7 along the mocap tracks, node 3 on turtlebot3 and node 7 on turtlebot1
#    fit at 0.05-0.16 m rms per node; the swapped assignment fits at 0.36-0.62 m.
# 3. Robots or anchors: all 28 pairs solved together (the still nodes' positions free, nodes 3 and 7
#    on their tracks; 0.19 m rms) put node 4 0.27 m from turtlebot4's marker and node 5 0.22 m from
#    turtlebot5's, and nodes 1, 2, 6, 8 at the arena's edge, 2.1-3.3 m from any mocap body: the
#    tags of the two standing robots, and four fixed anchors at the positions below (mocap `world`
#    frame; a survey, made once from this bag's mocap, sigma 0.1 m for the fit's ~0.1-0.2 m biases).
# 4. Range sigma (the ranges are raw ToF: not bias-calibrated). Against mocap, ranges between two
#    tags on robots read 0.2-0.44 m long and node 3's (turtle03: its antenna or a blocked line of
#    sight) 0.1-0.5 m long; robot-anchor ranges are within -0.09..+0.26 m (the anchors' fit absorbs
#    part of their offsets). So 0.3 m for tag-to-tag pairs and node 3's, 0.15 m for the others.
# Odometry: /cali/turtle0{1,3,4,5}/odom (the calibrated odometry; covariances all zero: the density
# below, 5x what the TIERS recording identified for these TurtleBots, datasets/noise/tiers.json).
# Its pose's orientation never changes while the robots turn (turtle01 141 deg, turtle03 123 deg
# by twist.angular.z and by the mocap): `heading: twist` integrates the heading from angular.z,
# which stays within 0.6 deg of the mocap yaw over the bag (docs/ros2.md).
# /cali/turtle05/odom has empty headers (stamp 0): its receive time is used, shifted by the median
# header-minus-receive offset of the other odometry topics (-4160411.05 s: the bag replays a
# recording made 48 days before). /turtle02/odom: robot turtle02 stands still, has no mocap body and,
# by 1-3, no UWB node: nothing could link or score it, so it is ignored; /turtle0{1,3,4}/odom are
# empty. Truth: /vrpn_client_node/turtlebot{n}_cap/pose. Not used: the chairs' mocap, the
# depthai detections (a type with no definition), /rosout, /microk8s_chatter.
distro: foxy
uwb_nodes:
  "3": {robot: turtle03}
  "7": {robot: turtle01}
  "4": {robot: turtle04}
  "5": {robot: turtle05}
  "1": {position: [4.07, 9.24], sigma_m: 0.1}
  "2": {position: [5.28, -0.67], sigma_m: 0.1}
  "6": {position: [6.73, 8.41], sigma_m: 0.1}
  "8": {position: [0.51, 6.20], sigma_m: 0.1}
topics:
  - {topic: "/cali/turtle05/odom", kind: odometry, robot: turtle05, density: [0.01, 0.01, 0.01], heading: twist,
     stamp: bag, clock_offset_s: -4160411.05}
  - {topic: "/cali/turtle{n}/odom", kind: odometry, robot: "turtle{n}", density: [0.01, 0.01, 0.01],
     heading: twist}
  - {topic: "/turtle{n}/odom", kind: ignore}
  - {topic: "/uwb/tof/n_3/n_{b}/distance", kind: uwb_range, nodes: ["3", "{b}"], sigma_m: 0.3}
  - {topic: "/uwb/tof/n_{a}/n_3/distance", kind: uwb_range, nodes: ["{a}", "3"], sigma_m: 0.3}
  - {topic: "/uwb/tof/n_4/n_5/distance", kind: uwb_range, nodes: ["4", "5"], sigma_m: 0.3}
  - {topic: "/uwb/tof/n_4/n_7/distance", kind: uwb_range, nodes: ["4", "7"], sigma_m: 0.3}
  - {topic: "/uwb/tof/n_7/n_5/distance", kind: uwb_range, nodes: ["7", "5"], sigma_m: 0.3}
  - {topic: "/uwb/tof/n_{a}/n_{b}/distance", kind: uwb_range, nodes: ["{a}", "{b}"], sigma_m: 0.15}
  - {topic: "/vrpn_client_node/turtlebot{n}_cap/pose", kind: truth, robot: "turtle0{n}"}
  - {topic: "/vrpn_client_node/{body}/pose", kind: ignore}
