"""The chi-square consistency gate of :class:`.graph.PoseGraph`: a loop's residual against the graph's
own prediction of the relative pose (with its marginal uncertainty), and the pairwise check by which
a second loop vouches for a held one (PCM-like cycle test).
"""

from __future__ import annotations

import gtsam
import numpy as np

from .covariance import ros_to_gtsam
from .pose3 import to_pose3

__all__ = ["ConsistencyGate"]


class ConsistencyGate:
    """Mixin of :class:`.graph.PoseGraph` (its state is set up there)."""

    def _checkable(self, i: int, j: int, comp: list[int] | None = None):
        """(predicted T_ij, its covariance from the graph in GTSAM order) or None where no loop ties
        the two keyframes' segments (the graph knows nothing of their relative pose)."""
        comp = self._components() if comp is None else comp
        if comp[self._segment[i]] != comp[self._segment[j]]:
            return None
        Ti, Tj = to_pose3(self._pose_estimate(i)), to_pose3(self._pose_estimate(j))
        pred = Ti.between(Tj)
        if i == j:
            return pred, np.zeros((6, 6))
        joint = self._isam.jointMarginalCovariance(gtsam.KeyVector([i, j]))
        sigma = np.block([[joint.at(i, i), joint.at(i, j)], [joint.at(j, i), joint.at(j, j)]])
        J = np.hstack([-pred.inverse().AdjointMap(), np.eye(6)])
        return pred, J @ sigma @ J.T

    @staticmethod
    def _max_sigma_m(cov_gtsam: np.ndarray) -> float:
        return float(np.sqrt(max(np.linalg.eigvalsh(cov_gtsam[3:, 3:]).max(), 0.0)))

    @staticmethod
    def _chi2(predicted, rel: np.ndarray, cov_ros: np.ndarray) -> float:
        """Squared Mahalanobis distance of a loop measurement from the graph's prediction.

        Predicted ``T_mq = T_m^-1 T_q``; with right perturbations of both poses its
        tangent error is ``xi_q - Ad(T_mq^-1) xi_m``, so the prediction's covariance is
        ``J Sigma J^T`` with J = [-Ad(T_mq^-1), I] over the joint marginal Sigma.
        """
        pred, P = predicted
        err = gtsam.Pose3.Logmap(to_pose3(rel).between(pred))
        S = P + ros_to_gtsam(cov_ros)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow is a NaN the caller refuses
            return float(err @ np.linalg.solve(S, err))

    def _pair_consistent(self, a: tuple, b: tuple) -> bool:
        """Whether loops a and b (each (from, to, T_from_to, ROS cov), graph indices) close a
        consistent cycle: ``T_a^-1 * T_graph(a.from -> b.from) * T_b * T_graph(b.to -> a.to) = I``
        within the gate, each graph part tied and within ``hold_sigma_m``. Loop b may run the
        other way round (its ends swapped)."""
        comp = self._components()
        same = lambda i, j: comp[self._segment[i]] == comp[self._segment[j]]  # noqa: E731
        (fa, ta, za, ca), (fb, tb, zb, cb) = a, b
        inv_b = not (same(fa, fb) and same(ta, tb))
        if inv_b:
            fb, tb = tb, fb
        g1, g2 = self._checkable(fa, fb, comp), self._checkable(tb, ta, comp)
        if g1 is None or g2 is None or max(self._max_sigma_m(g1[1]), self._max_sigma_m(g2[1])) > self.hold_sigma_m:
            return False
        # (pose, GTSAM-order covariance of its right perturbation, inverted in the cycle)
        terms = [(to_pose3(za), ros_to_gtsam(ca), True), (g1[0], g1[1], False),
                 (to_pose3(zb), ros_to_gtsam(cb), inv_b), (g2[0], g2[1], False)]

        def cycle(xis):
            T = gtsam.Pose3()
            for (X, _, inv), xi in zip(terms, xis):
                Xp = X.compose(gtsam.Pose3.Expmap(xi))
                T = T.compose(Xp.inverse() if inv else Xp)
            return gtsam.Pose3.Logmap(T)
        zero = [np.zeros(6)] * 4
        err = cycle(zero)
        S = np.zeros((6, 6))
        eps = 1e-6
        for k, (_, C, _) in enumerate(terms):
            J = np.zeros((6, 6))
            for d in range(6):
                xis = list(zero)
                xis[k] = np.eye(6)[d] * eps
                J[:, d] = (cycle(xis) - err) / eps
            S += J @ C @ J.T
        return float(err @ np.linalg.solve(S, err)) <= self.consistency_gate
