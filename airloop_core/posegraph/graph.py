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
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

import gtsam
import numpy as np

from airloop_core.geometry import QUAT_TOLERANCE, InvalidPose, as_pose, quat_to_matrix
from airloop_core.rejection import ReasonError

from .covariance import InvalidCovariance, check_covariance, gtsam_to_ros, ros_to_gtsam
from .io import write_g2o, write_session, write_tum

__all__ = ["REASONS", "OdometryNoise", "PoseGraph", "Rejected"]

REASONS = {
    # keyframes
    "keyframe_bad_pose": "keyframe pose has NaN/inf, a quaternion more than 1 % off unit norm, a position beyond "
                         "max_loop_translation_m or a wrong shape",
    "keyframe_bad_stamp": "keyframe stamp is NaN/inf",
    "keyframe_duplicate": "a keyframe with this id is already in the graph",
    "keyframe_out_of_order": "keyframe id or stamp not newer than the newest keyframe",
    "keyframe_jump_held": "keyframe id or stamp jumps implausibly far ahead (max_id_jump, max_stamp_jump_s); held "
                          "until the next keyframe confirms it, so one bad keyframe cannot lock the graph",
    "keyframe_jump_confirmed": "a held far-ahead keyframe was confirmed by the next one (a parked robot) and added",
    "keyframe_jump_refused": "a held far-ahead keyframe was not confirmed by the next keyframe; dropped",
    "keyframe_bad_covariance": "keyframe odometry covariance invalid; the noise model was used",
    "odometry_covariance_inconsistent": "odometry covariance shrank between keyframes; the noise model was used",
    "odometry_jump": "implausible motion between keyframes (odometry reset); a new segment was started",
    "odometry_reset": "the caller reported an odometry reset; a new segment was started",
    "odometry_gap": "odometry was interrupted between keyframes; the edge's covariance was inflated",
    "session_start": "the first keyframe after a loaded earlier session starts a segment of its own (a new "
                     "odometry frame), tied to the old map by loops",
    # loops
    "loop_unknown_keyframe": "loop names a keyframe id that is not (or no longer expected) in the graph",
    "loop_stamp_mismatch": "loop's keyframe stamp differs from the keyframe's stamp",
    "loop_self": "loop joins a keyframe to itself",
    "loop_duplicate": "a loop between these two keyframes is already in the graph",
    "loop_inconsistent": "loop's residual exceeds the consistency gate given the graph's own uncertainty",
    "loop_held": "the graph cannot check this loop alone (its keyframes are in segments no loop ties yet, "
                 "or too loosely tied); it waits for a second loop consistent with it",
    "loop_held_expired": "a held loop saw no consistent second loop within hold_keyframes keyframes; dropped",
    "loop_held_overflow": "too many held loops; the oldest was dropped",
    "loop_held_voucher_rejected": "a held loop was inserted because a second loop vouched for it, then that second "
                                  "loop failed the gate: the held loop was taken out again and waits on",
    "loop_bad_pose": "loop relative pose has NaN/inf, a quaternion more than 1 % off unit norm, or a translation "
                     "beyond max_loop_translation_m",
    "loop_bad_covariance": "loop covariance is missing, non-finite, asymmetric or not positive definite",
    "loop_pending_overflow": "too many loops waiting for their keyframes; the oldest was dropped",
    "loop_pending_expired": "loop waited for a keyframe that never came (a newer one arrived)",
    # optimiser
    "optimizer_error": "GTSAM refused an update; its factors were removed and the graph rebuilt",
}

ROBUST_KERNELS = ("huber", "cauchy", "dcs", "none")


class Rejected(ReasonError):
    """Input refused by :class:`PoseGraph`; ``reason`` is a key of :data:`REASONS`."""

    REASONS = REASONS


@dataclass(frozen=True)
class OdometryNoise:
    """Standard deviations of an odometry edge when the odometry gives no usable covariance.

    sigma_trans = trans_floor_m + trans_per_m * distance;
    sigma_rot = rot_floor_rad + rot_per_m * distance + rot_per_rad * |turned angle|.
    """

    trans_floor_m: float = 0.01
    trans_per_m: float = 0.05
    rot_floor_rad: float = float(np.deg2rad(0.1))
    rot_per_m: float = float(np.deg2rad(0.5))
    rot_per_rad: float = 0.05

    def __post_init__(self):
        for k, v in self.__dict__.items():
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"OdometryNoise.{k} must be finite and >= 0, got {v!r}")
        if self.trans_floor_m <= 0 or self.rot_floor_rad <= 0:
            raise ValueError("OdometryNoise floors must be > 0 (a zero sigma is a singular noise model)")

    def covariance(self, distance_m: float, angle_rad: float) -> np.ndarray:
        """Diagonal 6x6 covariance in ROS order for a motion of this size."""
        st = self.trans_floor_m + self.trans_per_m * distance_m
        sr = self.rot_floor_rad + self.rot_per_m * distance_m + self.rot_per_rad * abs(angle_rad)
        return np.diag([st * st] * 3 + [sr * sr] * 3)


def _to_pose3(p: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Quaternion(p[6], p[3], p[4], p[5]), gtsam.Point3(*p[:3]))


def _from_pose3(T: gtsam.Pose3) -> np.ndarray:
    q = T.rotation().toQuaternion().coeffs()  # (x, y, z, w)
    out = np.concatenate([np.asarray(T.translation(), dtype=np.float64), q])
    if out[6] < 0:
        out[3:] = -out[3:]
    return out


def _rotation_angle(T: gtsam.Pose3) -> float:
    return float(np.linalg.norm(gtsam.Rot3.Logmap(T.rotation())))


def _rotate_covariance(cov_ros: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A ROS-order covariance about world axes, expressed about the axes of a frame with rotation R."""
    A = np.zeros((6, 6))
    A[:3, :3] = R.T
    A[3:, 3:] = R.T
    return A @ cov_ros @ A.T


class PoseGraph:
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
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(float(relinearize_threshold))
        params.relinearizeSkip = 1
        # QR: odometry edges mix confident axes (planar z/roll/pitch) with loose ones; the
        # Cholesky factorisation declared such chains indeterminate where QR solves them.
        params.setFactorization("QR")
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

    # ------------------------------------------------------------ state

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def keyframe_ids(self) -> list[int]:
        return list(self._ids)

    @property
    def n_segments(self) -> int:
        return (self._segment[-1] + 1) if self._segment else 0

    def _reject(self, reason: str, message: str):
        self.counts[reason] += 1
        raise Rejected(reason, message)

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
            return gtsam.PriorFactorPose3(i, _to_pose3(pose7), self._noise(cov, robust=False))
        return gtsam.BetweenFactorPose3(i, j, _to_pose3(pose7), self._noise(cov, robust=(kind == "loop")))

    # ------------------------------------------------------------ keyframes

    def add_keyframe(self, keyframe_id: int, stamp: float, odom_pose, odom_covariance=None, *,
                     reset: bool = False, gap: bool = False) -> int:
        """Add a keyframe with its odometry pose (and, optionally, that pose's 6x6 ROS-order
        covariance about the odometry frame's axes, growing along the run); returns its index.

        The odometry edge from the previous keyframe takes its covariance from the
        growth of ``odom_covariance`` between the two (rotated into the previous
        keyframe's body axes) when both are given and consistent, else from
        :attr:`odometry_noise`. ``reset``: the odometry restarted (no edge to the
        previous keyframe); ``gap``: odometry messages were missing in between.
        """
        kid = int(keyframe_id)
        t = float(stamp)
        if not np.isfinite(t):
            self._reject("keyframe_bad_stamp", f"keyframe {kid} stamp {stamp!r}")
        try:
            pose = as_pose(odom_pose, f"keyframe {kid} pose", quat_tolerance=QUAT_TOLERANCE)
        except InvalidPose as e:
            self._reject("keyframe_bad_pose", str(e))
        self._check_extent(pose, "keyframe_bad_pose", f"keyframe {kid} position")
        if kid in self._index:
            self._reject("keyframe_duplicate", f"keyframe {kid} is already in the graph")
        if self._ids and (kid < self._ids[-1] or t <= self._stamps[-1]):
            self._reject("keyframe_out_of_order",
                         f"keyframe {kid} at {t:.6f} s after keyframe {self._ids[-1]} at {self._stamps[-1]:.6f} s")
        args = (kid, t, pose, odom_covariance, reset, gap)
        held, self._suspect = self._suspect, None
        if held is not None:
            if not self._jumps(held[0], held[1], kid, t):
                self.counts["keyframe_jump_confirmed"] += 1
                self._add_keyframe(*held)
                return self._add_keyframe(*args)
            self.counts["keyframe_jump_refused"] += 1
        # (the first keyframe after a loaded session is a day or a week on, and has nothing of its own
        # session to be judged against)
        if self._ids and not self._session_start and self._jumps(self._ids[-1], self._stamps[-1], kid, t):
            self.counts["keyframe_jump_held"] += 1
            self._suspect = args
            return None
        return self._add_keyframe(*args)

    def _check_extent(self, pose: np.ndarray, reason: str, what: str) -> None:
        """Refuse (``reason``) a pose whose translation lies beyond ``max_loop_translation_m`` on any axis
        (per axis: nothing overflows on the way)."""
        if not np.abs(pose[:3]).max() <= self.max_loop_translation_m:
            self._reject(reason, f"{what} {pose[:3].tolist()} m is beyond max_loop_translation_m "
                                 f"{self.max_loop_translation_m:g}")

    def _jumps(self, id0: int, t0: float, id1: int, t1: float) -> bool:
        """Whether keyframe (id1, t1) lies implausibly far after (id0, t0), or not after it at all."""
        return not (id0 < id1 <= id0 + self.max_id_jump and t0 < t1 <= t0 + self.max_stamp_jump_s)

    def _add_keyframe(self, kid: int, t: float, pose: np.ndarray, odom_covariance, reset: bool, gap: bool) -> int:
        cov = None
        if odom_covariance is not None:
            raw = np.asarray(odom_covariance, dtype=np.float64)
            if raw.size == 36 and np.all(raw == 0):
                # All zero: the odometry's start (nothing accumulated yet) or "unknown"; only an
                # edge whose other end has a real covariance reads it, as the start.
                cov = np.zeros((6, 6))
            else:
                try:
                    cov = check_covariance(raw, f"keyframe {kid} odometry covariance")
                except InvalidCovariance:
                    self.counts["keyframe_bad_covariance"] += 1
        idx = len(self._ids)
        new_factors: list[tuple] = []
        segment = self._segment[-1] if self._segment else 0
        map_to_odom = self.map_to_odom()
        self._odom.append(pose)  # the edge covariance below reads it; rolled back on error
        try:
            if idx == 0:
                new_factors.append(("prior", 0, 0, pose, self.prior_cov))
                guess = pose
            else:
                prev = idx - 1
                rel = _from_pose3(_to_pose3(self._odom[prev]).between(_to_pose3(pose)))
                dt = t - self._stamps[prev]
                dist = float(np.linalg.norm(rel[:3]))
                angle = _rotation_angle(_to_pose3(rel))
                jump = dist > self.max_speed_mps * dt or angle > self.max_turn_rate_rps * dt
                if reset or jump or self._session_start:
                    self.counts["session_start" if self._session_start else
                                "odometry_reset" if reset else "odometry_jump"] += 1
                    segment += 1
                    guess = _from_pose3(_to_pose3(map_to_odom) * _to_pose3(pose))
                    new_factors.append(("prior", idx, idx, guess, self.reset_cov))
                else:
                    edge_cov = self._odometry_edge_covariance(prev, cov, dist, angle)
                    if gap:
                        self.counts["odometry_gap"] += 1
                        edge_cov = edge_cov * self.gap_inflation
                    new_factors.append(("odom", prev, idx, rel, edge_cov))
                    guess = _from_pose3(_to_pose3(self._pose_estimate(prev)) * _to_pose3(rel))
        except BaseException:
            self._odom.pop()
            raise
        self._ids.append(kid)
        self._stamps.append(t)
        self._odom_cov.append(cov)
        self._segment.append(segment)
        self._index[kid] = idx
        self._session_start = False
        values = gtsam.Values()
        values.insert(idx, _to_pose3(guess))
        self._commit(new_factors, values)
        self._expire_held(idx)
        self._retry_pending()
        return idx

    def load_session(self, ids, stamps, poses, edges, odometry=None) -> int:
        """Start from an earlier session's graph; returns the number of keyframes loaded.

        ``ids`` (n,) increasing, ``stamps`` (n,) increasing, ``poses`` (n, 7) its optimised
        keyframe poses (map frame), ``edges`` [(from id, to id, T_from_to pose7, ROS-order
        covariance)] as :func:`airloop_core.posegraph.io.read_g2o` gives them, ``odometry``
        (n, 7) its raw keyframe odometry (default: the optimised poses). An edge between
        consecutive keyframes is odometry, any other a loop (robust kernel). Where consecutive
        keyframes have no odometry edge a segment starts (the file keeps no priors): the first
        is anchored as the first keyframe always is, later ones weakly where they were, so the
        loaded loops decide again how they fit. The map frame stays the old session's: the
        next keyframe added starts a segment of its own (``session_start``; today's odometry
        frame is not yesterday's), and loops to the old keyframes tie it in as after any reset.
        Only on an empty graph; bad input raises ``ValueError`` naming what, leaving the graph empty.
        """
        if len(self._ids):
            raise ValueError(f"load_session needs an empty graph; this one has {len(self._ids)} keyframes")
        ids = np.asarray(ids).ravel()
        n = len(ids)
        if n == 0:
            return 0
        if not np.issubdtype(ids.dtype, np.integer) or np.any(ids < 0):
            raise ValueError("session keyframe ids must be non-negative integers")
        ids = ids.astype(np.int64)
        st = np.asarray(stamps, dtype=np.float64).ravel()
        if len(st) != n or not np.all(np.isfinite(st)):
            raise ValueError(f"session stamps must be {n} finite values, got {len(st)}")
        if np.any(np.diff(ids) <= 0) or np.any(np.diff(st) <= 0):
            raise ValueError("session keyframe ids and stamps must both increase")
        opt = [as_pose(p, f"session keyframe {int(k)} pose") for k, p in zip(ids, np.asarray(poses).reshape(n, 7))]
        odo = opt if odometry is None else [as_pose(p, f"session keyframe {int(k)} odometry pose")
                                             for k, p in zip(ids, np.asarray(odometry).reshape(n, 7))]
        index = {int(k): i for i, k in enumerate(ids)}
        factors: list[tuple] = []
        chained = set()
        for a, b, rel, cov in edges:
            if int(a) not in index or int(b) not in index:
                raise ValueError(f"session edge {a} -> {b} names a keyframe that is not in the session")
            i, j = index[int(a)], index[int(b)]
            if i == j:
                raise ValueError(f"session edge {a} -> {b} joins a keyframe to itself")
            rel = as_pose(rel, f"session edge {a} -> {b} pose")
            cov = check_covariance(cov, f"session edge {a} -> {b} covariance")
            odometric = j == i + 1 and j not in chained
            if odometric:
                chained.add(j)
            factors.append(("odom" if odometric else "loop", i, j, rel, cov))
        segment, segments = 0, []
        for i in range(n):
            if i > 0 and i not in chained:
                segment += 1
                factors.append(("prior", i, i, opt[i], self.reset_cov))
            segments.append(segment)
        factors.insert(0, ("prior", 0, 0, opt[0], self.prior_cov))
        values = gtsam.Values()
        for i in range(n):
            values.insert(i, _to_pose3(opt[i]))
        self._ids, self._stamps = [int(k) for k in ids], [float(t) for t in st]
        self._odom, self._odom_cov, self._segment = list(odo), [None] * n, segments
        self._index = index
        for kind, i, j, _, _ in factors:
            if kind == "loop":
                self._loop_pairs.add((min(i, j), max(i, j)))
                self.n_loops += 1
        self._commit(factors, values, iterations=self.extra_iterations)
        self._session_start = True
        self.n_loaded = n
        return n

    def _expire_held(self, newest: int) -> None:
        keep = [h for h in self._held if newest - max(h[0], h[1]) <= self.hold_keyframes]
        if len(keep) < len(self._held):
            self.counts["loop_held_expired"] += len(self._held) - len(keep)
        self._held = deque(keep, maxlen=self._held.maxlen)

    def _odometry_edge_covariance(self, prev: int, cov_j, dist: float, angle: float) -> np.ndarray:
        """Covariance of the odometry increment prev -> new, about the new keyframe's body axes.

        Odometry covariances (ROS convention: ``p' = p + dt``, ``R' = Exp(dr) R``, about
        the odometry frame's axes) propagate as ``P_j = F P_i F^T + Q_ij`` with
        ``F = [[I, -[p_j - p_i]x], [0, I]]``; the increment's ``Q_ij`` is what is left.
        GTSAM's between error is a perturbation about the target's body axes:
        ``T_j Exp(xi)`` with ``xi = R_j^T (dt, dr)``.
        """
        cov_i = self._odom_cov[prev]
        model = self.odometry_noise.covariance(dist, angle)
        if cov_i is None or cov_j is None or not np.any(cov_j):
            return model
        d = self._odom[prev + 1][:3] - self._odom[prev][:3] if prev + 1 < len(self._odom) else None
        if d is None:
            raise AssertionError("the new keyframe's pose must be stored before its edge covariance")
        F = np.eye(6)
        F[:3, 3:] = -np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
        growth = cov_j - F @ cov_i @ F.T
        scale = max(float(np.abs(cov_j).max()), 1e-300)
        w, v = np.linalg.eigh(0.5 * (growth + growth.T))
        if w[0] < -1e-3 * scale:  # rounding and axes the odometry does not propagate are tolerated
            self.counts["odometry_covariance_inconsistent"] += 1
            return model
        # A step too small to show in the accumulated covariance still gets the model's floor.
        floor = min(self.odometry_noise.trans_floor_m, self.odometry_noise.rot_floor_rad) ** 2
        growth = (v * np.maximum(w, floor)) @ v.T
        return _rotate_covariance(growth, quat_to_matrix(self._odom[prev + 1][3:]))

    # ------------------------------------------------------------ loops

    def add_loop(self, query_id: int, match_id: int, relative_pose_match_query, covariance, *,
                 query_stamp: float | None = None, match_stamp: float | None = None) -> str:
        """Add the loop edge match -> query with ``T_match_query`` and its ROS-order covariance.

        Returns 'added'; 'held' when the graph cannot check it alone and no held loop
        corroborates it yet (see ``hold_sigma_m``; 'added' again, for both, once one does);
        or 'pending' when the query keyframe has not arrived yet (its id is newer than
        every keyframe); raises :class:`Rejected` otherwise.
        """
        q, m = int(query_id), int(match_id)
        try:
            rel = as_pose(relative_pose_match_query, f"loop {m} -> {q} relative pose", quat_tolerance=QUAT_TOLERANCE)
        except InvalidPose as e:
            self._reject("loop_bad_pose", str(e))
        self._check_extent(rel, "loop_bad_pose", f"loop {m} -> {q} translation")
        try:
            cov = check_covariance(covariance, f"loop {m} -> {q} covariance")
        except InvalidCovariance as e:
            self._reject("loop_bad_covariance", str(e))
        if q == m:
            self._reject("loop_self", f"loop joins keyframe {q} to itself")
        for name, s in (("query_stamp", query_stamp), ("match_stamp", match_stamp)):
            if s is not None and not np.isfinite(float(s)):
                self._reject("loop_stamp_mismatch", f"loop {m} -> {q} {name} is {s!r}")
        newest = self._ids[-1] if self._ids else -1
        missing = [k for k in (q, m) if k not in self._index]
        if missing and all(k > newest for k in missing) and self._pending.maxlen:
            # Keyframe ids only grow: an id newer than every keyframe may still arrive.
            if len(self._pending) == self._pending.maxlen:
                self.counts["loop_pending_overflow"] += 1
            self._pending.append((q, m, rel, cov, query_stamp, match_stamp))
            return "pending"
        return self._add_loop_now(q, m, rel, cov, query_stamp, match_stamp)

    def _add_loop_now(self, q, m, rel, cov, query_stamp, match_stamp) -> str:
        for kid in (q, m):
            if kid not in self._index:
                self._reject("loop_unknown_keyframe", f"loop {m} -> {q}: keyframe {kid} is not in the graph")
        iq, im = self._index[q], self._index[m]
        for name, s, i in (("query", query_stamp, iq), ("match", match_stamp, im)):
            if s is not None and abs(float(s) - self._stamps[i]) > self.stamp_tolerance_s:
                self._reject("loop_stamp_mismatch",
                             f"loop {m} -> {q}: {name} stamp {float(s):.6f} s, keyframe {self._ids[i]} "
                             f"has {self._stamps[i]:.6f} s")
        pair = (min(iq, im), max(iq, im))
        if pair in self._loop_pairs or any((min(h[0], h[1]), max(h[0], h[1])) == pair for h in self._held):
            self._reject("loop_duplicate", f"loop {m} -> {q} is already in the graph")
        if self.consistency_gate is None:
            self._insert_loop(iq, im, rel, cov)
            return "added"
        checkable = self._checkable(im, iq)
        if checkable is not None:
            d2 = self._chi2(checkable, rel, cov)
            if not d2 <= self.consistency_gate:  # NaN (an overflowing residual) fails too
                self._reject("loop_inconsistent", f"loop {m} -> {q}: chi2 {d2:.1f} > gate {self.consistency_gate:g}")
            if self._max_sigma_m(checkable[1]) <= self.hold_sigma_m:
                self._insert_loop(iq, im, rel, cov)
                return "added"
        # The gate could not have refused a wrong loop here: a second, consistent loop must vouch for it.
        for k, (hq, hm, hrel, hcov) in enumerate(self._held):
            if self._pair_consistent((im, iq, rel, cov), (hm, hq, hrel, hcov)):
                del self._held[k]
                before = self._estimate
                self._insert_loop(hq, hm, hrel, hcov)
                try:
                    return self._add_loop_now(q, m, rel, cov, None, None)  # now checkable: through the gate
                except Rejected:
                    # the voucher failed the gate: it vouched for nothing, so the held loop goes back to waiting
                    self._remove_loop(hq, hm, before)
                    self._held.insert(k, (hq, hm, hrel, hcov))
                    self.counts["loop_held_voucher_rejected"] += 1
                    raise
        if len(self._held) == self._held.maxlen:
            self.counts["loop_held_overflow"] += 1
        self.counts["loop_held"] += 1
        self._held.append((iq, im, rel, cov))
        return "held"

    def _insert_loop(self, iq: int, im: int, rel: np.ndarray, cov: np.ndarray) -> None:
        self._loop_pairs.add((min(iq, im), max(iq, im)))
        self._commit([("loop", im, iq, rel, cov)], gtsam.Values(), iterations=self.extra_iterations)
        self.n_loops += 1

    def _remove_loop(self, iq: int, im: int, estimate: gtsam.Values | None) -> None:
        """Take the loop edge between indices ``iq`` and ``im`` out again: iSAM2 rebuilt without it,
        starting from ``estimate`` (the graph's estimate before the loop went in)."""
        pair = (min(iq, im), max(iq, im))
        self._factors = [f for f in self._factors if not (f[0] == "loop" and (min(f[1], f[2]), max(f[1], f[2])) == pair)]
        self._loop_pairs.discard(pair)
        self.n_loops -= 1
        self._estimate = estimate
        self._rebuild(extra_values=gtsam.Values(), dropped=[])

    def _components(self) -> list[int]:
        """Per segment, the smallest segment it is tied to by accepted loops (union-find)."""
        root = list(range(self.n_segments))

        def find(a):
            while root[a] != a:
                root[a] = root[root[a]]
                a = root[a]
            return a
        for kind, i, j, _, _ in self._factors:
            if kind == "loop":
                a, b = find(self._segment[i]), find(self._segment[j])
                root[max(a, b)] = min(a, b)
        return [find(a) for a in range(len(root))]

    def groups(self) -> np.ndarray:
        """(n,) per keyframe (keyframe order) the group of segments accepted loops tie it into: the
        smallest segment index of the group. Keyframes of one group lie in one consistent frame."""
        comp = self._components()
        return np.array([comp[s] for s in self._segment], dtype=np.int64)

    def _checkable(self, i: int, j: int, comp: list[int] | None = None):
        """(predicted T_ij, its covariance from the graph in GTSAM order) or None where no loop ties
        the two keyframes' segments (the graph knows nothing of their relative pose)."""
        comp = self._components() if comp is None else comp
        if comp[self._segment[i]] != comp[self._segment[j]]:
            return None
        Ti, Tj = _to_pose3(self._pose_estimate(i)), _to_pose3(self._pose_estimate(j))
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
        err = gtsam.Pose3.Logmap(_to_pose3(rel).between(pred))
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
        terms = [(_to_pose3(za), ros_to_gtsam(ca), True), (g1[0], g1[1], False),
                 (_to_pose3(zb), ros_to_gtsam(cb), inv_b), (g2[0], g2[1], False)]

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

    def _retry_pending(self) -> None:
        if not self._pending:
            return
        newest = self._ids[-1]
        keep = deque(maxlen=self._pending.maxlen)
        while self._pending:
            item = self._pending.popleft()
            missing = [k for k in item[:2] if k not in self._index]
            if not missing:
                try:
                    self._add_loop_now(*item)
                except Rejected:
                    pass  # counted by _add_loop_now
            elif all(k > newest for k in missing):
                keep.append(item)
            else:
                self.counts["loop_pending_expired"] += 1
        self._pending = keep

    @property
    def n_pending(self) -> int:
        return len(self._pending)

    @property
    def n_held(self) -> int:
        """Loops waiting for a second loop consistent with them (see ``hold_sigma_m``)."""
        return len(self._held)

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
                self._factors.append(("prior", i, i, _from_pose3(values.atPose3(i)), self.reset_cov))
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
            return _from_pose3(self._estimate.atPose3(idx))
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
        return _from_pose3(_to_pose3(self._pose_estimate(i)) * _to_pose3(self._odom[i]).inverse())

    def marginal_covariance(self, keyframe_id: int) -> np.ndarray:
        """ROS-order 6x6 marginal covariance of a keyframe's optimised pose."""
        if int(keyframe_id) not in self._index:
            raise KeyError(f"keyframe {keyframe_id} is not in the graph")
        return gtsam_to_ros(self._isam.marginalCovariance(self._index[int(keyframe_id)]))

    def edges(self) -> list[tuple[str, int, int, np.ndarray, np.ndarray]]:
        """Every accepted factor as (kind 'prior'|'odom'|'loop', from id, to id, pose7, ROS covariance)."""
        return [(k, self._ids[i], self._ids[j], p.copy(), c.copy()) for k, i, j, p, c in self._factors]

    def write_tum(self, path):
        """Optimised keyframe trajectory as TUM (atomic)."""
        _, stamps, poses = self.trajectory()
        return write_tum(path, stamps, poses)

    def write_session(self, folder):
        """The session folder a later session starts from (:func:`.io.write_session`, :meth:`load_session`):
        one TUM file per group of :meth:`groups`, the segments that share a frame."""
        ids, stamps, poses = self.trajectory()
        _, _, odom = self.odometry_trajectory()
        edges = [(a, b, p, c) for k, a, b, p, c in self.edges() if k != "prior"]
        return write_session(folder, ids, stamps, poses, odom, edges, groups=self.groups())

    def write_g2o(self, path):
        """The graph (optimised poses, odometry and loop edges; priors are not part of g2o) as g2o (atomic)."""
        ids, _, poses = self.trajectory()
        edges = [(a, b, p, c) for k, a, b, p, c in self.edges() if k != "prior"]
        return write_g2o(path, ids, poses, edges)
