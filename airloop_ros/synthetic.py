"""Moved to :mod:`airloop_ros.testing.synthetic` (the node's testing API).

Transitional: re-exports for importers not yet updated; delete once nothing
imports ``airloop_ros.synthetic``.
"""

from .testing.synthetic import circle_route, place_image

__all__ = ["circle_route", "place_image"]
