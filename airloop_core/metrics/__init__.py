"""Loop-closure and lifelong-learning metrics (numpy only, ROS-free).

Retrieval metrics take ``sim`` (Q x D similarities), ``gt`` (Q x D bool) and
``exclude`` (None, ``'diagonal'`` or a boolean mask from
:func:`exclusion_mask`). The two recall-at-100%-precision forms are named
apart on purpose; see :mod:`.recall_at_100p`. :func:`candidate_metrics`
scores an online detector's reported best matches instead.
"""

from .candidates import candidate_metrics
from .ate import ate
from .exclusion import exclusion_mask
from .lifelong import lifelong_summary
from .pr_curve import pr_curve
from .recall_at_100p import recall_at_100p_global, recall_at_100p_per_query
from .recall_at_n import recall_at_n

__all__ = [
    "ate",
    "candidate_metrics",
    "exclusion_mask",
    "lifelong_summary",
    "pr_curve",
    "recall_at_100p_global",
    "recall_at_100p_per_query",
    "recall_at_n",
]
