"""The node's work without ROS: frames and odometry in, verified loop candidates out.

:class:`~airloop_ros.pipeline.engine.Engine` composes one module per concurrent part, each owning
its state and its lock: ``admission`` (what the ROS callbacks call; never waits), ``worker`` (pose,
keyframe, descriptor, retrieval), ``verifier`` (geometric verification), ``reembedder`` (database
descriptors follow the model), plus what they share: ``records`` (what they hand each other),
``queues``, ``retrieval`` (database + query model under one lock), ``pose_history``, ``keyframe_selection``,
``depth_pairing``, ``proximity``, ``trunk_cache``, ``candidates`` and ``status``.
``engine_build`` builds the parts from the typed settings; ``engine_feedback`` takes the backend's
poses and verified loops back in. ``training/`` is the trainer, one more
concurrent part (:mod:`airloop_ros.pipeline.training`).
"""
