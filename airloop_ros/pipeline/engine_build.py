"""The engine's construction: every part built from the node's configuration, each handed only the
sections it reads (the composition root's wiring, kept out of :mod:`airloop_ros.pipeline.engine`).

================  ==========================================================================
part              sections
================  ==========================================================================
PoseHistory       ``odom`` (history, tolerances, reset)
KeyframeSelector  ``keyframes``
Admission         ``model`` (input size), ``environment.initial``, ``odom.reset_backward_jump_s``
database          ``model.dim``, ``retrieval.within_environment``, ``reembed``
FleetStore        ``fleet``, ``model``, ``retrieval`` (its gate), ``verification``
DepthPairing      ``depth``
VerificationStage ``verification``, ``retrieval`` (max_candidates), ``depth`` (wait_s)
Trainer           ``training``, ``state``, ``reembed`` (and the whole config for the state check
                  and the learner process)
TrunkCache        ``reembed.trunk_cache_mb``
Reembedder        ``reembed``
ProximityMap      ``proximity``
Worker            ``retrieval``, ``odom``, ``training``, ``environment``; how many matches it
                  fetches is the verifier's (:meth:`VerificationStage.fetch_count`)
LoopFeedback      ``training``, ``verification`` (verified loops, the backend's poses)
StatusView        ``training``
================  ==========================================================================
"""

from __future__ import annotations

import threading

import torch

from airloop_core.proximity import ProximityConfig as ProximityGeometry
from airloop_ros.fleet.sharing import FleetStore
from airloop_ros.pipeline.admission import Admission
from airloop_ros.pipeline.candidates import CandidateOutput
from airloop_ros.pipeline.depth_pairing import DepthPairing
from airloop_ros.pipeline.engine_feedback import LoopFeedback
from airloop_ros.pipeline.keyframe_selection import KeyframeSelector
from airloop_ros.pipeline.pose_history import PoseHistory
from airloop_ros.pipeline.proximity import ProximityMap
from airloop_ros.pipeline.queues import DropOldestQueue
from airloop_ros.pipeline.records import embed_snapshot
from airloop_ros.pipeline.reembedder import Reembedder
from airloop_ros.pipeline.retrieval import RetrievalState
from airloop_ros.ros.stats import Stats
from airloop_ros.pipeline.status import StatusView
from airloop_ros.pipeline.trunk_cache import TrunkCache
from airloop_ros.pipeline.verifier import VerificationStage
from airloop_ros.pipeline.worker import Worker
from airloop_ros.settings import NodeConfig
from airloop_ros.storage.database import KeyframeDatabase
from airloop_ros.pipeline.training.allocator import limit_arenas
from airloop_ros.pipeline.training.learner_setup import learner_from_params, make_snapshot
from airloop_ros.pipeline.training.trainer import Trainer

__all__ = ["build_parts"]


def build_parts(eng, cfg: NodeConfig, on_candidate, log, learner) -> None:
    """The parts of ``eng`` (an :class:`~airloop_ros.pipeline.engine.Engine`), wired to each other and to its
    callables (``_busy``, ``_on_verified``, ``_reembed_to``, ``alive``)."""
    eng.stats = Stats()
    if cfg.compute.torch_threads > 0:
        torch.set_num_threads(cfg.compute.torch_threads)
    limit_arenas(cfg.memory.malloc_arenas)  # before this engine starts its threads
    odom, model, reembed = cfg.odom, cfg.model, cfg.reembed
    eng.input_size = (model.input_height, model.input_width)
    eng.history = PoseHistory(odom.history_size, odom.tolerance_s, odom.max_gap_s, odom.quat_tolerance,
                              odom.reset_backward_jump_s)
    k = cfg.keyframes
    eng.selector = KeyframeSelector(k.min_distance_m, k.min_rotation_deg, k.max_interval_s, k.min_interval_s)
    eng._frames = DropOldestQueue(cfg.image.queue_size)
    eng._pushes = DropOldestQueue(cfg.training.queue_size)
    eng._stop = threading.Event()
    eng._threads = []

    learner = learner if learner is not None else learner_from_params(cfg)
    db = KeyframeDatabase(model.dim, cfg.retrieval.within_environment, reembed.thumbnail_quality,
                          keep_thumbnails=reembed.enabled)
    eng.retrieval = RetrievalState(db, make_snapshot(learner), reembed.enabled)
    eng.admission = Admission(eng._frames, eng.history, eng.stats, log, eng.input_size, cfg.environment.initial,
                              odom.reset_backward_jump_s)
    eng.fleet = (FleetStore.from_config(cfg.fleet, model, cfg.retrieval, cfg.verification, eng.retrieval.query.model,
                                        eng.stats, eng.admission.drop) if cfg.fleet.enabled else None)
    eng.output = CandidateOutput(eng.stats, on_candidate, robot_id=eng.fleet.robot_id if eng.fleet else "")
    d = cfg.depth
    eng.pairing = (DepthPairing(d.buffer_size, int(round(d.tolerance_s * 1e9)), eng.admission.drop)
                   if d.topic else None)
    eng.verifier = (VerificationStage(cfg.verification, cfg.retrieval, d, eng.retrieval, eng.pairing, eng.stats, log,
                                      eng.output, eng.admission.drop, eng._stop, on_verified=eng._on_verified,
                                      fleet=eng.fleet)
                    if cfg.verification.enabled else None)
    eng.trainer = Trainer(cfg, learner, eng._pushes, eng.retrieval, eng.selector, eng.stats, log,
                          set_environment=eng.admission.set_environment,
                          wake_reembedder=lambda: eng.reembedder.notify(),
                          drop=eng.admission.drop, stop=eng._stop, busy=eng._busy,
                          last_image=lambda: eng.admission.last_image_mono, reembed_to=eng._reembed_to)
    # Frozen stages: the worker describes through their output once per keyframe (the trainer's
    # memory item too), and the re-embedder runs only the trained stages on what it cached.
    trunk = (TrunkCache(reembed.trunk_cache_mb * 2**20 if reembed.enabled else 0, eng.stats)
             if learner.model.freeze_stages > 0 else None)
    eng.reembedder = Reembedder(reembed, eng.retrieval, eng.stats, log, embed_snapshot,
                                latest=lambda: eng.trainer.latest, stop=eng._stop, busy=eng._busy,
                                trunk=trunk if trunk is not None and trunk.max_bytes else None)
    pc = cfg.proximity
    eng.proximity = (ProximityMap(ProximityGeometry(pc.base_radius_m, pc.n_sigma, pc.max_radius_m, pc.drift_per_m,
                                                    pc.max_yaw_deg, pc.max_per_keyframe),
                                  eng.stats, log, eng.admission.drop, hypothesis_keyframes=pc.hypothesis_keyframes)
                     if pc.enabled and eng.verifier is not None else None)
    eng.worker = Worker(cfg.retrieval, odom, cfg.training, cfg.environment, eng._frames, eng._pushes, eng.history,
                        eng.selector, eng.retrieval, eng.stats, log, embed_snapshot, latest=lambda: eng.trainer.latest,
                        on_matches=eng.verifier or eng.output, begin_environment=eng.admission.begin_environment,
                        wake_trainer=eng.trainer.notify, drop=eng.admission.drop, stop=eng._stop,
                        fleet=eng.fleet, trunk=trunk, pairing=eng.pairing, proximity=eng.proximity,
                        fetch_count=eng.verifier.fetch_count if eng.verifier is not None else None,
                        verifies=eng.verifier is not None)
    if eng.pairing is not None and d.buffer_size < cfg.image.queue_size:
        log.warning(f"depth.buffer_size {d.buffer_size} < image.queue_size {cfg.image.queue_size}: "
                    "when the worker lags, keyframes lose their depth before verification (depth_evicted)")
    eng.feedback = LoopFeedback(cfg.training, cfg.verification, eng.trainer, eng.retrieval, eng.worker,
                                eng.proximity, eng.stats, lambda: eng.session_first_id)
    eng._status = StatusView(cfg.training, eng.stats, eng.admission, eng.trainer, eng.retrieval, eng._frames,
                             eng._pushes, eng.selector, eng.alive)
    eng._log = log
