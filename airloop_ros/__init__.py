"""ROS 2 wrapper of airloop_core: the online lifelong loop-closure node and its pose-graph backend.

Rooms (each sub-package's docstring says what it owns):

- ``loop_node/``: ``airloop_node``, the rclpy node: topics, services, diagnostics, the camera mount.
- ``pipeline/``: the node's work without ROS (:class:`~airloop_ros.pipeline.engine.Engine`), one module per
  concurrent part: admission, worker, verifier, re-embedder, and what they hand each other;
  ``pipeline/training/``: the trainer thread or the learner process, the state file, ``airloop-train``.
- ``storage/``: the keyframe database and the keyframe store.
- ``backend/``: ``airloop_pose_graph``, the GTSAM backend node and its ``/tf`` broadcast.
- ``fleet/``: several robots sharing keyframes over DDS (wire format, authentication, store).
- ``ros/``: what both nodes share: message conversions, QoS, lifecycle, the process life cycle, counters.
- ``settings/``: the parameter table, validation, the generated YAML and the typed sections.
- ``replay/``: bags replayed through nodes over DDS, their scoring, and ``make demo``.
- ``testing/``: the testing API (DDS harness, synthetic place images) for tests, benches and the demo.
"""
