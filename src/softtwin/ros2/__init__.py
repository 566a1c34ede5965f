"""ROS 2 bridge of softtwin: the robot's state on the ROS graph, targets and e-stop from it.

``softtwin ros2 --sim`` (or ``--serial PORT``, or ``--server URL --token T``) publishes one robot
namespace (joint states, TF, tip pose, TOF ranges, IMUs, RViz markers) and takes targets and
e-stops (docs/guide-ros2.md).

Modules: :mod:`.convert` (pose -> message numbers, no ROS), :mod:`.source` (the robot: serial,
twin or a ``softtwin serve`` server; no ROS), :mod:`.node` (the rclpy node), :mod:`.msgbuild`
(builds the ``tf2_msgs`` interface package that PyPI lacks). Only :mod:`.node` imports rclpy.
"""
