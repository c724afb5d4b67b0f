"""ROS 2 wrapper of airloop_core: the online lifelong loop-closure node."""
