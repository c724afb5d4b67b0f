"""Lifelong loop-closure benchmark reproducing the AirLoop paper's experiments (ROS-free).

Pipeline: ``streams`` (bags, data-set folders, synthetic world) -> ``splits``
(train/test per environment) -> ``protocol`` (one pass through a
``LifelongLearner``, evaluation after every environment -> R matrices) ->
``cells`` (one resumable JSON per (ablation, method, seed)) -> ``summary`` /
``tables`` / ``plots`` (AP/BWT/FWT, Markdown tables, PNGs). CLI: ``cli``.
"""

__all__ = ["__version__"]
__version__ = "0.1.0"
