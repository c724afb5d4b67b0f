"""The ROS plumbing both nodes share: message <-> numpy conversions (``messages``: stamps, poses;
``image_messages``: images and depth), QoS profiles (``qos``), the managed lifecycle mode
(``lifecycle``), blocking service work off the executor (``service_worker``) and the WARN for
unknown parameters (``param_check``).
"""
