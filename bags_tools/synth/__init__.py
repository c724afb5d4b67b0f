"""A procedural multi-environment world: the embedded default data of this project.

``world.generate(seed, ...)`` yields FrameRecords (image, depth, pose, K) of
several environments; ``cli`` writes them to a bag.
"""
