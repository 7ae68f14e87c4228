"""ROS plumbing: message <-> numpy conversions, QoS, time sync, bag I/O."""
