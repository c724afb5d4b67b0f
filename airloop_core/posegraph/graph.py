"""The keyframe pose graph: odometry chain + robust loop edges, optimised with iSAM2.

One graph node per keyframe (its odometry pose is the initial guess). Between
consecutive keyframes of one odometry segment a ``BetweenFactorPose3`` holds
the odometry's relative motion; a loop candidate adds a ``BetweenFactorPose3``
``match -> query`` with the measured ``T_match_query`` under a robust kernel,
so that a wrong loop with a confident covariance is down-weighted instead of
bending the map. The first keyframe is anchored by a prior at its odometry
pose (the map frame starts equal to the odometry frame); a keyframe after an
odometry reset starts a new segment, anchored by a weak prior where the
latest map <- odom correction puts it, until a loop ties it to the rest.

Frames and orders:
- poses are ``[x y z qx qy qz qw]`` (world <- body); ``T_world_query =
  T_world_match * T_match_query``;
- covariances arrive in ROS order (x y z rot_x rot_y rot_z) and are
  permuted into GTSAM's (rot, trans) tangent order (:mod:`.covariance`). A
  relative-pose covariance is that of the perturbation ``xi`` in
  ``T = T_hat * Exp(xi)``, i.e. expressed in the frame of the edge's target
  (query) body: GTSAM's ``BetweenFactor`` convention.

Bad input never reaches GTSAM: every refusal raises :class:`Rejected` with a
``reason`` (a key of :data:`REASONS`) and is counted in :attr:`PoseGraph.counts`.

The class is composed of one mixin per concept, sharing the state set up here:
:mod:`.keyframes` (the odometry chain), :mod:`.segments`, :mod:`.loops`, :mod:`.gate`
(the consistency gate), :mod:`.sessions` (load and write) and :mod:`.optimizer` (iSAM2).
"""

from __future__ import annotations

from collections import Counter, deque

import gtsam
import numpy as np

from .gate import ConsistencyGate
from .keyframes import Keyframes, OdometryNoise
from .loops import Loops
from .optimizer import ROBUST_KERNELS, Optimizer
from .reasons import REASONS, Rejected
from .segments import Segments
from .sessions import Sessions

__all__ = ["REASONS", "ROBUST_KERNELS", "OdometryNoise", "PoseGraph", "Rejected"]


class PoseGraph(Keyframes, Loops, ConsistencyGate, Segments, Sessions, Optimizer):
    """Incremental keyframe pose graph (see module docstring).

    Parameters
    ----------
    robust_kernel: 'cauchy' (default), 'dcs' (dynamic covariance scaling),
        'huber' or 'none', applied to loop edges only; ``robust_param`` is its
        parameter (Cauchy's/Huber's threshold on the whitened residual, DCS's
        Phi). A true loop after long drift starts with a large residual too, so
        the kernel must let it pull over the extra iterations; a false loop
        stays inconsistent with the rest and keeps a small weight.
        ``bench/bench_posegraph.py`` compares the kernels with false loops.
    odometry_noise: :class:`OdometryNoise` used when a keyframe has no usable covariance.
    prior_sigmas: (trans m, rot rad) of the first keyframe's anchor.
    reset_sigmas: (trans m, rot rad) of a new segment's anchor after an odometry reset:
        weak, so that the first loop to the rest of the graph decides where it lies.
    max_speed_mps / max_turn_rate_rps: motion between consecutive keyframes
        faster than this is an odometry jump (reset). Rotation alone is weak
        evidence of a reset (robots and the synthetic world pivot on the spot,
        a quarter turn between keyframes 0.2 s apart), so the turn-rate default
        only catches absurd spins; each false reset would cost an odometry edge.
    gap_inflation: covariance factor of an odometry edge across a reported gap.
    stamp_tolerance_s: how far a loop's stamps may differ from its keyframes'.
    max_pending: bound on loops waiting for a keyframe not seen yet.
    consistency_gate: chi-square threshold (6 dof; default 50, p ~ 1e-8) or None
        (off): a loop whose residual, against the graph's marginal uncertainty
        of the two keyframes' relative pose plus the loop's own covariance,
        exceeds it is refused (``loop_inconsistent``) before it can pull. Only
        as good as the odometry's covariance: an overconfident one refuses true
        loops (then raise the gate or turn it off and rely on the kernel).
        The gate passes a residual up to ``sqrt(gate)`` times the prediction's
        sigma, so it can only refuse a wrong loop where the graph ties the two
        keyframes well: a loop between segments no loop joins yet, or whose
        predicted relative translation has a sigma (graph part, largest axis)
        above ``hold_sigma_m``, is held (``loop_held``) until a second loop
        arrives that is pairwise consistent with it (the cycle loop A, graph,
        loop B, graph within the gate, both graph parts within
        ``hold_sigma_m``; PCM-like); then both go in (the second through the
        gate). Held loops are bounded (``max_held``) and expire
        ``hold_keyframes`` keyframes after their newer keyframe. Off with the gate.
        A held loop that a second loop vouched for is taken out again when that
        second loop then fails the gate: the graph is as if neither came.
    max_stamp_jump_s / max_id_jump: a keyframe this far ahead of the newest one
        (stamp or id) is held until the next keyframe confirms it (it follows the
        held one within the same limits: a parked robot, a new session) and dropped
        otherwise (``keyframe_jump_*``): one bad keyframe cannot make every later
        one "out of order". The first keyframe of a graph, and the first after
        :meth:`load_session`, have nothing of their own session to be judged by.
    max_loop_translation_m: a loop translation, or a keyframe position, beyond
        this is refused (``loop_bad_pose``, ``keyframe_bad_pose``): no graph is that
        large, and the gate's arithmetic on such values overflows.
    relinearize_threshold / extra_iterations: iSAM2 settings (extra update
        calls after a loop closure relinearise, so the robust weights follow
        the graph as it moves).
    """

    def __init__(self, robust_kernel: str = "cauchy", robust_param: float = 5.0,
                 odometry_noise: OdometryNoise | None = None, prior_sigmas=(1e-3, 1e-4),
                 reset_sigmas=(1000.0, 3.0), max_speed_mps: float = 30.0, max_turn_rate_rps: float = 60.0,
                 gap_inflation: float = 10.0, stamp_tolerance_s: float = 1e-3, max_pending: int = 100,
                 relinearize_threshold: float = 0.01, extra_iterations: int = 20,
                 consistency_gate: float | None = 50.0, hold_sigma_m: float = 2.0, hold_keyframes: int = 20,
                 max_held: int = 20, max_stamp_jump_s: float = 3600.0, max_id_jump: int = 1_000_000,
                 max_loop_translation_m: float = 1e5):
        if robust_kernel not in ROBUST_KERNELS:
            raise ValueError(f"robust_kernel must be one of {ROBUST_KERNELS}, got {robust_kernel!r}")
        if not (np.isfinite(robust_param) and robust_param > 0):
            raise ValueError(f"robust_param must be > 0, got {robust_param!r}")
        for name, val in (("max_speed_mps", max_speed_mps), ("max_turn_rate_rps", max_turn_rate_rps),
                          ("gap_inflation", gap_inflation), ("max_stamp_jump_s", max_stamp_jump_s),
                          ("max_id_jump", max_id_jump)):
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"{name} must be > 0, got {val!r}")
        if not stamp_tolerance_s >= 0:
            raise ValueError(f"stamp_tolerance_s must be >= 0, got {stamp_tolerance_s!r}")
        if consistency_gate is not None and not (np.isfinite(consistency_gate) and consistency_gate > 0):
            raise ValueError(f"consistency_gate must be > 0 (chi-square, 6 dof) or None, got {consistency_gate!r}")
        self.consistency_gate = None if consistency_gate is None else float(consistency_gate)
        if not (np.isfinite(hold_sigma_m) and hold_sigma_m > 0):
            raise ValueError(f"hold_sigma_m must be > 0, got {hold_sigma_m!r}")
        if int(hold_keyframes) < 1 or int(max_held) < 1:
            raise ValueError(f"hold_keyframes and max_held must be >= 1, got {hold_keyframes!r}, {max_held!r}")
        self.hold_sigma_m = float(hold_sigma_m)
        self.hold_keyframes = int(hold_keyframes)
        self._held: deque = deque(maxlen=int(max_held))  # (q, m, rel, cov) by index, oldest first
        if int(max_pending) < 0 or int(extra_iterations) < 0:
            raise ValueError("max_pending and extra_iterations must be >= 0")
        self.robust_kernel = robust_kernel
        self.robust_param = float(robust_param)
        self.odometry_noise = odometry_noise or OdometryNoise()
        self.prior_cov = self._sigmas_cov(prior_sigmas, "prior_sigmas")
        self.reset_cov = self._sigmas_cov(reset_sigmas, "reset_sigmas")
        self.max_speed_mps = float(max_speed_mps)
        self.max_turn_rate_rps = float(max_turn_rate_rps)
        self.gap_inflation = float(gap_inflation)
        self.stamp_tolerance_s = float(stamp_tolerance_s)
        self.max_stamp_jump_s = float(max_stamp_jump_s)
        self.max_id_jump = int(max_id_jump)
        if not max_loop_translation_m > 0:  # inf: no bound
            raise ValueError(f"max_loop_translation_m must be > 0, got {max_loop_translation_m!r}")
        self.max_loop_translation_m = float(max_loop_translation_m)
        self._suspect: tuple | None = None  # a far-ahead keyframe waiting for the next one to confirm it
        self.extra_iterations = int(extra_iterations)
        params = self._isam2_params(relinearize_threshold)
        self._isam_params = params
        self._isam = gtsam.ISAM2(params)
        self.counts: Counter = Counter()
        # Per keyframe (index = GTSAM key): id, stamp, odometry pose, segment.
        self._ids: list[int] = []
        self._stamps: list[float] = []
        self._odom: list[np.ndarray] = []
        self._odom_cov: list[np.ndarray | None] = []
        self._segment: list[int] = []
        self._index: dict[int, int] = {}
        # Every accepted factor, for export and for rebuilding after an optimiser error.
        self._factors: list[tuple] = []  # (kind, i, j, pose7, cov_ros)
        self._loop_pairs: set[tuple[int, int]] = set()
        self._pending: deque = deque(maxlen=int(max_pending)) if int(max_pending) > 0 else deque(maxlen=0)
        self._estimate: gtsam.Values | None = None
        self.n_loops = 0
        self._session_start = False  # the next keyframe opens a new session (after load_session)
        self.n_loaded = 0

    @staticmethod
    def _sigmas_cov(sig, name: str) -> np.ndarray:
        st, sr = (float(v) for v in sig)
        if not (st > 0 and sr > 0 and np.isfinite(st) and np.isfinite(sr)):
            raise ValueError(f"{name} must be two sigmas > 0 (trans m, rot rad), got {sig!r}")
        return np.diag([st * st] * 3 + [sr * sr] * 3)

    # ------------------------------------------------------------ refusals (every mixin's input checks)

    def _reject(self, reason: str, message: str):
        self.counts[reason] += 1
        raise Rejected(reason, message)

    def _check_extent(self, pose: np.ndarray, reason: str, what: str) -> None:
        """Refuse (``reason``) a pose whose translation lies beyond ``max_loop_translation_m`` on any axis
        (per axis: nothing overflows on the way)."""
        if not np.abs(pose[:3]).max() <= self.max_loop_translation_m:
            self._reject(reason, f"{what} {pose[:3].tolist()} m is beyond max_loop_translation_m "
                                 f"{self.max_loop_translation_m:g}")
