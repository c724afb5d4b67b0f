"""AirLoop: lifelong loop-closure detection, the method as a ROS-free library."""

__version__ = "0.1.0"
