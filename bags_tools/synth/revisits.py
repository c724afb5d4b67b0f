"""Frame pairs of one place under two conditions of the same layout (meadow summer vs winter, ...).

The synthetic world keeps a layout's geometry under every condition of it, so a
frame of ``query_env`` whose ground-truth pose is near a map keyframe of
``map_env`` sees the same place under other light, weather or season. Used by
the verification tests that need true cross-condition revisits and far-apart
(wrong) pairs.
"""

from __future__ import annotations

import numpy as np

from airloop_core.groundtruth import pose_differences

from .world import SynthEnvironment

__all__ = ["condition_pairs"]


def condition_pairs(seed: int, map_env: str, query_env: str, frames: int, map_step: int = 2,
                    query_step: int = 6, max_dist_m: float = 1.5, max_yaw_deg: float = 20.0,
                    far_m: float = 8.0):
    """(map, query, revisits, far): the two :class:`SynthEnvironment` s, ``(map frame, query frame)``
    pairs where the query (every ``query_step``-th frame from 1) is within ``max_dist_m`` /
    ``max_yaw_deg`` of its nearest map keyframe (every ``map_step``-th frame), and for the queries with
    ``q % 4 == 1`` a map keyframe at least ``far_m`` away (drawn by the frame number: reproducible)."""
    world_map = SynthEnvironment(seed, map_env, frames)
    world_query = SynthEnvironment(seed, query_env, frames)
    keys = np.arange(0, frames, map_step)
    revisits, far = [], []
    for q in range(1, frames, query_step):
        d, dyaw = pose_differences(world_map.poses[keys], world_query.poses[q])
        m = int(np.argmin(d + 0.05 * dyaw))
        if d[m] <= max_dist_m and dyaw[m] <= max_yaw_deg:
            revisits.append((int(keys[m]), q))
        if q % 4 == 1:
            other = keys[d >= far_m]
            if len(other):
                far.append((int(other[(7 * q) % len(other)]), q))
    return world_map, world_query, revisits, far
