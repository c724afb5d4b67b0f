"""``airloop_node``: the rclpy node around the engine (:mod:`airloop_ros.pipeline`).

It converts messages, holds the parameters, creates the subscriptions, publishers and services
(``services``), publishes keyframes and loop candidates (``outputs``) and ``/diagnostics``
(``diagnostics``), and resolves the camera mount from ``/tf`` (``extrinsics``). ``main`` is the console
entry point. No method logic lives here.
"""
