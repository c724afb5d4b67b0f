"""The ROS plumbing both nodes share: message <-> numpy conversions (``messages``: stamps, poses;
``image_messages``: images and depth), QoS profiles (``qos``), the managed lifecycle mode
(``lifecycle``), the process life cycle of every executable (``process``), blocking service work
off the executor (``service_worker``), the WARN for unknown parameters (``param_check``) and the
thread-safe counters and rates behind the diagnostics (``stats``).
"""
