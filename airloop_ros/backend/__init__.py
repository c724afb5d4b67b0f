"""``airloop_pose_graph``: the pose-graph backend node fed by airloop_node.

``pose_graph_node`` converts keyframes, loop candidates and odometry into
:class:`airloop_core.posegraph.PoseGraph` calls and publishes the optimised path, the keyframes' map
poses and the map <- odom correction; ``tf_broadcast`` puts that correction on ``/tf``.
"""
