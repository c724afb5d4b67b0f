"""A fleet of nodes sharing keyframes over DDS: ``wire`` (one keyframe as
``airloop_msgs/SharedKeyframe`` carries it, checked), ``auth`` (signatures with the fleet key),
``sharing`` (this robot's keyframes out, the others' kept in a bounded store and queried).
"""
