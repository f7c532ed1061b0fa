"""ROS 2 interoperability: fleetloc_msgs (interfaces), the rmw_zenoh wire format (rmw_zenoh),
conversion between ROS messages and fleetloc observations and estimates (convert), and the rosbag2
writer (export); the rosbag2 replay source is datasets.rosbag2. docs/ros2.md says what a ROS 2
team publishes and gets back. `open_sides` makes the live server's two ROS 2 sides."""

from __future__ import annotations


def open_sides(session, options):
    """(inbound decoder of the topic map, the estimates' ROS publishers) of a `fleetloc serve --ros2`
    (transports.server_options.ServerOptions: ros2_map, ros2_domain, ros2_distro, ros2_frame);
    ServerError (one line) for a map that does not load. Imported on use: a server without --ros2
    never loads the ROS 2 code."""
    from fleetloc.datasets.ros2_topic_map import load_topic_map
    from fleetloc.transports.ros2.inbound import Ros2Inbound
    from fleetloc.transports.ros2.outbound import Ros2Outbound
    from fleetloc.transports.server_options import ServerError

    o = options
    try:
        tmap = load_topic_map(o.ros2_map) if o.ros2_map else None
    except (OSError, ValueError) as exc:
        raise ServerError(f"cannot use the ROS 2 topic map: {exc}") from exc
    return (Ros2Inbound(o.ros2_domain, tmap, o.ros2_distro),
            Ros2Outbound(session, o.ros2_domain, o.ros2_frame, o.ros2_distro))
