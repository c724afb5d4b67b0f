"""The iSAM2 side of :class:`.graph.PoseGraph`: factors and noise models, updates and the rebuild
after GTSAM refuses one, and what is read back out (trajectory, map <- odom, marginals, edges).

Every accepted factor is also kept as ``(kind, i, j, pose7, ROS covariance)`` in ``_factors``:
export reads it, and a rebuild starts iSAM2 afresh from it.
"""

from __future__ import annotations

import gtsam
import numpy as np

from .covariance import gtsam_to_ros, ros_to_gtsam
from .pose3 import from_pose3, to_pose3

__all__ = ["ROBUST_KERNELS", "Optimizer"]

ROBUST_KERNELS = ("huber", "cauchy", "dcs", "none")


class Optimizer:
    """Mixin of :class:`.graph.PoseGraph` (its state is set up there)."""

    @staticmethod
    def _isam2_params(relinearize_threshold: float) -> gtsam.ISAM2Params:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(float(relinearize_threshold))
        params.relinearizeSkip = 1
        # QR: odometry edges mix confident axes (planar z/roll/pitch) with loose ones; the
        # Cholesky factorisation declared such chains indeterminate where QR solves them.
        params.setFactorization("QR")
        return params

    # ------------------------------------------------------------ noise models

    def _noise(self, cov_ros: np.ndarray, robust: bool):
        gauss = gtsam.noiseModel.Gaussian.Covariance(ros_to_gtsam(cov_ros))
        if not robust or self.robust_kernel == "none":
            return gauss
        m = gtsam.noiseModel.mEstimator
        kernel = {"huber": m.Huber, "cauchy": m.Cauchy, "dcs": m.DCS}[self.robust_kernel].Create(self.robust_param)
        return gtsam.noiseModel.Robust.Create(kernel, gauss)

    def _factor(self, kind: str, i: int, j: int, pose7: np.ndarray, cov: np.ndarray):
        if kind == "prior":
            return gtsam.PriorFactorPose3(i, to_pose3(pose7), self._noise(cov, robust=False))
        return gtsam.BetweenFactorPose3(i, j, to_pose3(pose7), self._noise(cov, robust=(kind == "loop")))

    # ------------------------------------------------------------ optimisation

    def _commit(self, factors: list[tuple], values: gtsam.Values, iterations: int = 0) -> None:
        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            graph.add(self._factor(*f))
        try:
            self._isam.update(graph, values)
            for _ in range(iterations):
                self._isam.update()
            self._estimate = self._isam.calculateEstimate()
        except RuntimeError:
            self.counts["optimizer_error"] += 1
            self._rebuild(extra_values=values, dropped=factors)
            return
        self._factors.extend(factors)

    def _rebuild(self, extra_values: gtsam.Values, dropped: list[tuple]) -> None:
        """Start iSAM2 afresh from every accepted factor (the failed ones left out).

        A variable whose only factor was dropped keeps its guess through a weak
        prior at it, so the system stays determined.
        """
        values = gtsam.Values()
        for i in range(len(self._ids)):
            if self._estimate is not None and self._estimate.exists(i):
                values.insert(i, self._estimate.atPose3(i))
            elif extra_values.exists(i):
                values.insert(i, extra_values.atPose3(i))
        constrained = {f[1] for f in self._factors} | {f[2] for f in self._factors}
        for i in range(len(self._ids)):
            if i not in constrained:
                self._factors.append(("prior", i, i, from_pose3(values.atPose3(i)), self.reset_cov))
        graph = gtsam.NonlinearFactorGraph()
        for f in self._factors:
            graph.add(self._factor(*f))
        self._isam = gtsam.ISAM2(self._isam_params)
        self._isam.update(graph, values)
        self._estimate = self._isam.calculateEstimate()
        for f in dropped:
            if f[0] == "loop":
                self._loop_pairs.discard((min(f[1], f[2]), max(f[1], f[2])))

    # ------------------------------------------------------------ results

    def _pose_estimate(self, idx: int) -> np.ndarray:
        if self._estimate is not None and self._estimate.exists(idx):
            return from_pose3(self._estimate.atPose3(idx))
        return self._odom[idx]

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keyframe ids (n,) uint64, stamps (n,), optimised poses (n, 7)) in keyframe order."""
        poses = np.array([self._pose_estimate(i) for i in range(len(self._ids))]).reshape(-1, 7)
        return np.asarray(self._ids, dtype=np.uint64), np.asarray(self._stamps, dtype=np.float64), poses

    def odometry_trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids, stamps, raw odometry poses) of the keyframes."""
        return (np.asarray(self._ids, dtype=np.uint64), np.asarray(self._stamps, dtype=np.float64),
                np.array(self._odom).reshape(-1, 7))

    def map_to_odom(self) -> np.ndarray:
        """T_map_odom of the newest keyframe's segment: ``T_map_kf * T_odom_kf^-1`` (identity when empty)."""
        if not self._ids:
            return np.array([0.0, 0, 0, 0, 0, 0, 1])
        i = len(self._ids) - 1
        return from_pose3(to_pose3(self._pose_estimate(i)) * to_pose3(self._odom[i]).inverse())

    def marginal_covariance(self, keyframe_id: int) -> np.ndarray:
        """ROS-order 6x6 marginal covariance of a keyframe's optimised pose."""
        if int(keyframe_id) not in self._index:
            raise KeyError(f"keyframe {keyframe_id} is not in the graph")
        return gtsam_to_ros(self._isam.marginalCovariance(self._index[int(keyframe_id)]))

    def edges(self) -> list[tuple[str, int, int, np.ndarray, np.ndarray]]:
        """Every accepted factor as (kind 'prior'|'odom'|'loop', from id, to id, pose7, ROS covariance)."""
        return [(k, self._ids[i], self._ids[j], p.copy(), c.copy()) for k, i, j, p, c in self._factors]
