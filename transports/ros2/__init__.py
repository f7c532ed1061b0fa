"""ROS 2 interoperability: fleetloc_msgs (interfaces), the rmw_zenoh wire format (rmw_zenoh),
conversion between ROS messages and fleetloc observations and estimates (convert), and the rosbag2
writer (export); the rosbag2 replay source is datasets.rosbag2. docs/ros2.md says what a ROS 2
team publishes and gets back."""
