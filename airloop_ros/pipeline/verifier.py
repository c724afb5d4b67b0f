"""The verification thread: a keyframe's retrieval matches -> geometrically checked ones -> the output.

Plugged in as the worker's ``on_matches``: :meth:`VerificationStage.__call__`
only enqueues (bounded, drop-oldest: ``verification_queue_full``), so neither
the worker nor any callback thread runs OpenCV. The thread, per keyframe:

1. the depth image of its stamp from :class:`~airloop_ros.pipeline.depth_pairing.DepthPairing`
   (waiting up to ``depth.wait_s``; none: monocular), resized to the keyframe
   image (the model-size frame the worker described: what every keyframe keeps);
2. local features, once, stored with the keyframe in the database
   (:meth:`KeyframeDatabase.set_features`, under the retrieval lock), so later
   keyframes verify against them and they are saved with the state;
3. the top ``verification.top_k`` matches verified with
   :class:`airloop_core.verification.Verifier` against the camera's K (from
   CameraInfo, scaled to the keyframe image) and its lens distortion (CameraInfo's
   ``distortion_model`` and ``d``; normalised, so the same at any image size);
4. the matches passed on to the output with their results (``Matches.checks``):
   only the accepted ones with ``verification.required``, at most
   ``retrieval.max_candidates``; each accepted loop also to
   ``on_verified(query_id, match_id, query_pose, check)`` (the training memory's positive pair, the proximity
   map's hypothesis; ``check``: the :class:`~airloop_core.verification.verifier.VerificationResult`).

State: the camera model (K, its image size, the distortion) and the timing window, under
this part's ``_lock``; the queue has its own; the verifier (its ``body_T_camera``)
is swapped whole by :meth:`VerificationStage.set_body_T_camera`. Counts (``Stats``):
``verifications``, ``verifications_accepted``, ``verification_rejected.<reason>``
(a :data:`airloop_core.verification.REASONS` entry, or ``mono_with_depth_stream``:
a monocular fit refused by ``verification.mono``), ``verification_mode.<rgbd|mono|depth>``
(verifications that reached an estimate; ``depth``: the depth registration after the
features found no evidence either way), ``verification_accepted_mode.<mode>``,
``verification_depth_shed`` (that registration skipped because
``verification.depth_max_queue`` keyframes were waiting), ``verifications_not_needed``
(matches after the publishable ones were decided), ``verifications_shed`` (matches after the
best one, skipped while ``verification.shed_queue`` keyframes were waiting: the second step of
shedding load, before keyframes are dropped), ``verification_mono.<fallback>``,
``verification_skipped.<reason>`` (:data:`SKIP_REASONS`). A CameraInfo is refused, counted
as a drop, and the camera before it kept: ``camera_info_invalid`` (K, the size or D unusable:
NaN, a number of coefficients the model does not have, a distortion that turns back inside
the image), ``camera_info_distortion_model`` (a non-zero D of a model other than plumb_bob,
rational_polynomial, equidistant: verifying as if there were none would be silently wrong).

With a fleet (``fleet.enabled``): each keyframe's features, with K at its image
size, complete its share (:meth:`FleetStore.own_features`), and the other
robots' matches in the keyframe's :class:`Matches` (records
:class:`~airloop_ros.fleet.wire.SharedKeyframe`, carrying their own features) are
verified too, against the features they came with, when their camera is this
one (K and image size; else ``verification_skipped.foreign_camera_differs``). A share carries
K, not the distortion: with a distorted camera, own keyframes are shared without features and
other robots' are not verified (``verification_skipped.foreign_camera_distortion``);
counted as well under ``verifications_inter_robot`` (``_accepted``), after the
keyframe's own matches, and skipped while ``verification.shed_queue`` keyframes wait
(``verifications_inter_robot_shed``): the robot's own loops come first. They are
published besides the own ones (at most ``fleet.top_k``) and never become
training labels (their ids are another robot's).
"""

from __future__ import annotations

import dataclasses
import threading
import traceback
from collections import deque
from typing import Callable

import cv2
import numpy as np

from airloop_core.geometry import pose_to_matrix
from airloop_core.verification import (
    FeatureConfig,
    FeatureExtractor,
    LocalFeatures,
    UnsupportedDistortion,
    Verifier,
    VerifierConfig,
    check_distortion,
    check_distortion_in_image,
    check_intrinsics,
)
from airloop_ros.fleet.wire import SharedKeyframe
from airloop_ros.pipeline.depth_pairing import DepthPairing
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.records import Matches
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.settings import DepthConfig, RetrievalConfig, VerificationConfig

__all__ = ["VerificationStage", "SKIP_REASONS", "fetch_count", "scale_intrinsics"]

# Why a keyframe or a match was not verified (counted as verification_skipped.<reason>).
SKIP_REASONS = {
    "no_camera_info": "no valid CameraInfo received yet: K unknown",
    "match_without_features": "the matched keyframe has no features (before verification started, or a "
                              "state saved without them)",
    "feature_kind_mismatch": "the matched keyframe's features are of another kind (verification.features changed)",
    "features_failed": "feature extraction raised on this keyframe",
    "foreign_camera_differs": "another robot's keyframe comes from a camera with other intrinsics or image size "
                              "(one K verifies both sides)",
    "foreign_camera_distortion": "this camera has lens distortion, and another robot's keyframe says nothing of "
                                 "its own (a share carries K only)",
}

# Timing window of the median / p99 in the status.
_TIMES = 500


def scale_intrinsics(K: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
    """K of an image resized from ``from_hw`` to ``to_hw`` (pixel centres at integers: u' = (u + .5) s - .5)."""
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    k = np.array(K, np.float64)
    k[0, 0] *= sx
    k[0, 1] *= sx
    k[1, 1] *= sy
    k[0, 2] = (k[0, 2] + 0.5) * sx - 0.5
    k[1, 2] = (k[1, 2] + 0.5) * sy - 0.5
    return k


def fetch_count(verification: VerificationConfig, retrieval: RetrievalConfig) -> int:
    """Own matches retrieval fetches per keyframe for verification: the top ``verification.top_k`` are
    verified and at most ``retrieval.max_candidates`` published, so the larger of the two."""
    return max(retrieval.max_candidates, verification.top_k)


class VerificationStage:
    """``__call__(Matches)`` (worker thread), ``run()`` (its own thread), ``set_camera_info``, ``view()``,
    ``fetch_count()`` (asked by the worker).

    Sections read: ``verification`` (``shed_queue`` at each keyframe: a runtime parameter),
    ``retrieval`` (``max_candidates``: how many are published), ``depth`` (``wait_s``).
    """

    def __init__(self, cfg: VerificationConfig, retrieval_cfg: RetrievalConfig, depth_cfg: DepthConfig,
                 retrieval: RetrievalState, pairing: DepthPairing | None, stats: Stats, log,
                 output: Callable[[Matches], None], drop: Callable[[str, str], None], stop: threading.Event,
                 on_verified: Callable[..., None] | None = None, fleet=None):
        self.cfg, self.retrieval_cfg, self.depth_cfg = cfg, retrieval_cfg, depth_cfg
        self.retrieval = retrieval
        self.pairing = pairing
        self.stats = stats
        self.log = log
        self.output = output
        self.drop = drop
        self.stop = stop
        self.on_verified = on_verified
        self.fleet = fleet
        self.queue = DropOldestQueue(cfg.queue_size)
        self.extractor = FeatureExtractor(FeatureConfig(kind=cfg.features, n_features=cfg.n_features,
                                                        detect_width=cfg.detect_width, cloud_points=cfg.cloud_points))
        body = pose_to_matrix(np.asarray(cfg.body_T_camera, np.float64))
        # verification.depth_fallback is decided per pair (_depth_policy), so the verifier keeps its default.
        # Replaced whole (set_body_T_camera) when tf gives the extrinsics: a verification in progress
        # keeps the verifier it started with.
        self.verifier = Verifier(VerifierConfig(body_T_camera=body))
        self._lock = threading.Lock()
        self._camera = None  # (K, (height, width) it is for, Distortion)
        self._times: deque[float] = deque(maxlen=_TIMES)
        self._busy = False

    # ---------------------------------------------------------------- inputs (other threads)
    def set_camera_info(self, K, width: int, height: int, D=(), distortion_model: str = "") -> bool:
        """The colour camera's intrinsics and distortion (CameraInfo.k, width, height, d, distortion_model);
        False (counted) when unusable."""
        size = (int(height), int(width))
        why = check_intrinsics(K, size) if width > 0 and height > 0 else f"image size {width}x{height}"
        if why is not None:
            self.drop("camera_info_invalid", why)
            return False
        try:
            distortion = check_distortion(distortion_model, D)
        except UnsupportedDistortion as exc:
            self.drop("camera_info_distortion_model", str(exc))
            return False
        except ValueError as exc:
            self.drop("camera_info_invalid", str(exc))
            return False
        why = check_distortion_in_image(distortion, K, size)
        if why is not None:
            self.drop("camera_info_invalid", why)
            return False
        with self._lock:
            self._camera = (np.asarray(K, np.float64).reshape(3, 3).copy(), size, distortion)
        return True

    def set_body_T_camera(self, T) -> None:
        """The camera's pose in the body frame (4x4) for the verifications to come (any thread);
        ValueError (nothing changed) when it is not a rigid transform."""
        self.verifier = Verifier(dataclasses.replace(self.verifier.config, body_T_camera=T))

    def body_T_camera(self) -> np.ndarray:
        return self.verifier.config.body_T_camera.copy()

    def __call__(self, result: Matches) -> None:
        # the depth is taken now if it is there (it arrives with its image): a queue that lags
        # behind must not let the depth buffer evict it meanwhile
        depth = None if self.pairing is None else self.pairing.take(result.frame.stamp_ns, 0.0)
        if self.queue.put((result, depth)) is not None:
            self.drop("verification_queue_full", "verification falls behind the keyframe rate")

    def _waiting(self) -> int:
        """Keyframes queued behind the one being verified: the load the shedding steps read."""
        return len(self.queue)

    def pending(self) -> int:
        """Keyframes queued or being verified (the trainer yields while > 0)."""
        return len(self.queue) + int(self._busy)

    def close(self) -> None:
        self.queue.close()

    def view(self) -> dict:
        with self._lock:
            t = np.array(self._times)
        return {"verification_queue": len(self.queue),
                "verification_time_median_s": float(np.median(t)) if t.size else 0.0,
                "verification_time_p99_s": float(np.percentile(t, 99)) if t.size else 0.0,
                "verification_time_window": int(t.size)}

    # ---------------------------------------------------------------- thread
    def run(self) -> None:
        while not self.stop.is_set():
            item = self.queue.get(timeout=0.5)
            if item is None:
                continue
            self._busy = True
            try:
                self.process(*item)
            except Exception as exc:  # one bad keyframe must not stop verification
                self.drop("verification_error", f"{type(exc).__name__}: {exc}")
                self.log.debug(traceback.format_exc())
            finally:
                self._busy = False

    def _skip(self, reason: str, n: int = 1) -> None:
        self.stats.count(f"verification_skipped.{reason}", n)

    def _depth_for(self, result: Matches, depth: np.ndarray | None, camera_hw) -> np.ndarray | None:
        """The keyframe's depth at the keyframe image's size, or None (monocular; reason counted)."""
        if self.pairing is None:
            return None
        if depth is None:
            depth = self.pairing.take(result.frame.stamp_ns, self.depth_cfg.wait_s)
        if depth is None:
            self.stats.count("verification_without_depth")
            if self.pairing.evicted_near(result.frame.stamp_ns):
                self.drop("depth_evicted", "a keyframe's depth image left the depth buffer before the keyframe was "
                                           "described (the worker lagged): depth.buffer_size should cover "
                                           "image.queue_size")
            return None
        if camera_hw is not None and depth.shape != tuple(camera_hw):
            self.drop("depth_size_mismatch", f"depth image {depth.shape[1]}x{depth.shape[0]} is not the colour "
                                             f"camera's {camera_hw[1]}x{camera_hw[0]} (CameraInfo)")
            return None
        h, w = result.frame.rgb.shape[:2]
        if depth.shape != (h, w):
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)  # nearest: no edge mixing
        return depth

    def process(self, result: Matches, depth: np.ndarray | None = None) -> None:
        """Verify one keyframe's matches (``depth``: its depth image when already paired)."""
        with self._lock:
            camera = self._camera
        rgb = result.frame.rgb
        depth = self._depth_for(result, depth, None if camera is None else camera[1])
        try:
            feats = self.extractor.extract(rgb, depth)
        except ValueError as exc:
            self._skip("features_failed")
            self.log.debug(f"features of keyframe {result.keyframe_id}: {exc}")
            feats = None
        r = self.retrieval
        if feats is not None:
            with r.lock:
                if result.keyframe_id in r.db:  # a load may have replaced the database meanwhile
                    r.db.set_features(result.keyframe_id, feats)
        K = None if camera is None else scale_intrinsics(camera[0], camera[1], rgb.shape[:2])
        distortion = None if camera is None else camera[2]
        if self.fleet is not None:
            # a share carries K only: raw keypoints of a distorted camera would mislead the others
            shareable = distortion is None or distortion.identity
            self.fleet.own_features(result.keyframe_id, feats if shareable else None, K)
        own, older, near, foreign = _split(result)
        top = own[:self.cfg.top_k] + older + near + foreign[:self._fleet_top_k()]
        older = set(older)
        checks: list = [None] * len(result.matches)
        if camera is None:
            if top:
                self._skip("no_camera_info", len(top))
        elif feats is not None:
            # Own matches best first, until as many as can be published are decided: the rest
            # could not change what _publish sends, and each costs a feature fit.
            wanted = self.retrieval_cfg.max_candidates
            required = self.cfg.required
            shed_at = self.cfg.shed_queue
            loaded = bool(shed_at) and self._waiting() >= shed_at
            tries = 1 if loaded else len(top)  # under load: the best one only
            settled = tried = 0
            foreign_top = []
            for i in top:
                m, rec = result.matches[i]
                if isinstance(rec, SharedKeyframe):
                    foreign_top.append(i)  # after the own ones: other robots' work takes what is left
                    continue
                proximity = result.source(i) == "proximity"
                besides = proximity or i in older  # published besides the own ones when accepted
                if not besides and settled >= wanted:
                    self.stats.count("verifications_not_needed")
                    continue
                if tried >= tries:
                    self.stats.count("verifications_shed")
                    continue
                with r.lock:
                    mf = r.db.features(m.id) if m.id in r.db else None
                # under load the depth registration is kept for this keyframe's first match only (the best
                # appearance match, or a proximity one): across conditions it is what can verify anything
                checks[i] = self._verify(feats, mf, K, self._depth_policy(result.frame.env, rec.env),
                                         first=tried == 0, distortion=distortion)
                tried += 1
                accepted = checks[i] is not None and checks[i].accepted
                if besides:
                    kind = "proximity" if proximity else "older_session"
                    self.stats.count(f"verifications_{kind}")
                    if accepted:
                        self.stats.count(f"verifications_{kind}_accepted")
                elif not required or accepted:
                    settled += 1
            for i in foreign_top:
                if loaded or (shed_at and self._waiting() >= shed_at):
                    # own keyframes wait: the fleet's verification is what goes when the queue builds up
                    self.stats.count("verifications_inter_robot_shed")
                    continue
                checks[i] = self._verify_foreign(feats, result.frame.env, result.matches[i][1], K, distortion)
        self._publish(result, checks)

    def _depth_policy(self, query_env: str, match_env: str) -> bool:
        """verification.depth_fallback for this pair: may the depth registration decide it?"""
        policy = self.cfg.depth_fallback
        return policy == "always" or (policy == "cross_environment" and query_env != match_env)

    def fetch_count(self) -> int:
        """Own matches the worker retrieves per keyframe for this stage (:func:`fetch_count`)."""
        return fetch_count(self.cfg, self.retrieval_cfg)

    def _fleet_top_k(self) -> int:
        return self.fleet.top_k if self.fleet is not None else 0

    def _verify_foreign(self, query: LocalFeatures, query_env: str, rec: SharedKeyframe, K: np.ndarray,
                        distortion=None):
        """Another robot's keyframe against this one: one K must describe both cameras."""
        if rec.features is None or rec.K is None:
            self._skip("match_without_features")
            return None
        if distortion is not None and not distortion.identity:
            self._skip("foreign_camera_distortion")
            return None
        if tuple(rec.features.image_size) != tuple(query.image_size) or not np.allclose(rec.K, K, rtol=1e-3,
                                                                                         atol=1e-3):
            self._skip("foreign_camera_differs")
            return None
        res = self._verify(query, rec.features, K, self._depth_policy(query_env, rec.environment))
        if res is not None:
            self.stats.count("verifications_inter_robot")
            if res.accepted:
                self.stats.count("verifications_inter_robot_accepted")
        return res

    def _verify(self, query: LocalFeatures, match: LocalFeatures | None, K: np.ndarray, depth_policy: bool = True,
                first: bool = False, distortion=None):
        """``depth_policy``: verification.depth_fallback allows the depth registration for this pair; ``first``:
        the keyframe's first match, which keeps it under load (verification.depth_max_queue)."""
        if match is None:
            self._skip("match_without_features")
            return None
        if match.kind != query.kind:
            self._skip("feature_kind_mismatch")
            return None
        # the depth registration costs several feature fits: under load it goes first, before keyframes do
        loaded = self._waiting() >= self.cfg.depth_max_queue and not first
        verifier = self.verifier  # one extrinsics for the whole fit
        res = verifier.verify(query, match, K, depth_fallback=depth_policy and not loaded, distortion=distortion)
        if depth_policy and loaded and verifier.depth_applies(res, query, match):
            self.stats.count("verification_depth_shed")
        if res.accepted and res.mode == "mono" and not self._mono_allowed():
            res = dataclasses.replace(res, accepted=False, reason="mono_with_depth_stream")
        self.stats.count("verifications")
        with self._lock:
            self._times.append(res.time_s)
        if res.mode:
            self.stats.count(f"verification_mode.{res.mode}")
        if res.mode == "mono" and res.fallback:
            self.stats.count(f"verification_mono.{res.fallback}")
        if res.accepted:
            self.stats.count("verifications_accepted")
            self.stats.count(f"verification_accepted_mode.{res.mode}")
        else:
            self.stats.count(f"verification_rejected.{res.reason}")
        return res

    def _mono_allowed(self) -> bool:
        """verification.mono: 'always', 'never', or 'without_depth' (only while no depth stream exists)."""
        policy = self.cfg.mono
        if policy == "without_depth":
            return self.pairing is None or self.pairing.received == 0
        return policy == "always"

    def _publish(self, result: Matches, checks: list) -> None:
        """Own appearance matches up to retrieval.max_candidates, accepted proximity ones, other robots'."""
        keep = [i for i, c in enumerate(checks)
                if not self.cfg.required or (c is not None and c.accepted)]
        own, older, near, foreign = _split(result, keep)
        # a proximity guess, or an older session's match taken by rank alone, needs its check
        besides = [i for i in older + near if checks[i] is not None and checks[i].accepted]
        chosen = own[:self.retrieval_cfg.max_candidates] + besides + foreign[:self._fleet_top_k()]
        for i in chosen:
            m, rec = result.matches[i]
            c = checks[i]
            if c is not None and c.accepted and self.on_verified is not None and not isinstance(rec, SharedKeyframe):
                self.on_verified(result.keyframe_id, int(m.id), result.pose, c)
        if chosen or not self.cfg.required:
            self.output(dataclasses.replace(result, matches=tuple(result.matches[i] for i in chosen),
                                            checks=tuple(checks[i] for i in chosen),
                                            sources=tuple(result.source(i) for i in chosen),
                                            older=tuple(j for j, i in enumerate(chosen) if i in older)))


def _split(result: Matches, rows=None) -> tuple[list[int], list[int], list[int], list[int]]:
    """Indices (of ``rows``, default all) of own appearance matches, older sessions' best before the tie-in
    (:attr:`Matches.older`), own proximity ones, other robots'."""
    own, older, near, foreign = [], [], [], []
    marked = set(result.older)
    for i in range(len(result.matches)) if rows is None else rows:
        if isinstance(result.matches[i][1], SharedKeyframe):
            foreign.append(i)
        elif result.source(i) == "proximity":
            near.append(i)
        elif i in marked:
            older.append(i)
        else:
            own.append(i)
    return own, older, near, foreign
