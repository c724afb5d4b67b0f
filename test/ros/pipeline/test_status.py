"""The status view: every part's share, consistent with the parts it reads."""

from __future__ import annotations

import numpy as np

from airloop_ros.pipeline.engine import Engine
from airloop_ros.testing import TINY


def test_status_reports_each_part():
    eng = Engine(dict(TINY) | {"environment.initial": "lab", "training.enabled": False})
    eng.submit_image(10**9, "cam", np.zeros((60, 80, 3), np.uint8))
    eng.submit_image(10**9, "cam", np.zeros((60, 80, 3), np.uint8))  # same stamp: dropped
    st = eng.status()
    assert st["environment"] == "lab" and st["learner_environment"] is None
    assert st["image_queue"] == 1 and st["memory_queue"] == 0
    assert st["counts"]["images"] == 2 and st["drops"] == {"image_time_backwards": 1}
    assert (st["model_version"], st["query_model_version"], st["database_version"], st["database_size"]) == (0, 0, 0, 0)
    assert st["memory_fill"] == 0 and st["memory_capacity"] == eng.p["training.memory_capacity"]
    assert st["training_error"] is None and st["last_losses"] == {} and st["threads"] == {}
    assert st["next_keyframe_id"] == 0 and st["training_enabled"] is False
    # one accepted image: no gap statistics yet (too few stamps to know the period)
    assert st["image_stamps"] == {"stamp_rate_hz": 0.0, "gaps": 0, "missing": 0, "received_ratio": None,
                                  "lossy": False}
