"""The node's testing API: what the tests, the benches and the demo drive the node with.

Nothing in the node imports it. ``harness``: an rclpy harness with a probe node
over real DDS and waits with deadlines; ``synthetic``: deterministic place
images on a looping route (ground truth from the frame index).
"""

from airloop_ros.testing.harness import (
                      DEADLINE_SCALE,
                      TINY,
                      Probe,
                      RosHarness,
                      drive,
                      latest_status,
                      play_bag,
                      wait_for,
                      wait_matched,
                      wait_settled,
)
from airloop_ros.testing.synthetic import circle_route, place_image

__all__ = ["DEADLINE_SCALE", "TINY", "Probe", "RosHarness", "circle_route", "drive", "latest_status",
           "place_image", "play_bag", "wait_for", "wait_matched", "wait_settled"]
