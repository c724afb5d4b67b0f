"""A fleet of nodes sharing keyframes over DDS: this robot's keyframes out, the others' kept and queried.

Each node (``fleet.enabled``) publishes its keyframes on one topic shared by all
robots (``fleet.topic``, ``airloop_msgs/SharedKeyframe``): descriptor as half
floats, and what verification needs (keypoints, local descriptors, depths at
the keypoints, the camera's K). It keeps the other robots' keyframes in a
bounded store per robot (:class:`FleetStore`: ``fleet.max_keyframes_per_robot``
each and ``fleet.max_mib_per_robot`` bytes, ``fleet.max_mib`` for all, oldest out
first; ``fleet.max_robots`` robots) and the worker queries each
new own keyframe against them as well as against its own database; the
verification thread checks the best ``fleet.top_k`` like any other match
(RGB-D PnP on the other robot's depths) and the verified ones become
inter-robot candidates (``match_robot`` set).

Received keyframes are refused, each with a counted reason
(:class:`~airloop_ros.fleet.wire.FleetRejected`, the drop counter's key; ``dropped.fleet_*``
in the diagnostics) when, with a fleet key (:mod:`airloop_ros.fleet.auth`), the signature does
not verify (checked first) or the message sequence is not above the robot's last; when the robot
is not in ``fleet.allowed_robots``, or stamped ahead of this node's clock by more than
``fleet.max_stamp_ahead_s``; when (:func:`~airloop_ros.fleet.wire.decode`) the robot
id is empty or over 64 bytes, the model family or the
descriptor dimension differ from this node's, the descriptor is NaN/inf, zero
or of the wrong length, the keyframe was seen already (duplicate) or is older
than the robot's newest (replayed), or its features or intrinsics are
malformed. A keyframe carrying this node's own robot id and session is its own
(DDS delivers a node's publications to itself): ignored, counted as
``fleet_own_ignored``; the same id from another session is a second robot
configured with this robot's id (``fleet_robot_id_conflict``).

Sessions: every node start draws a random ``session``. A known robot with a new
session restarted (its ids begin again): its older keyframes are dropped
(``fleet_robot_restarts``) and the new ones stored; a keyframe of a session the
robot already left is a replay.

Descriptors are comparable across robots only when their models are: the
model family is the architecture, input size, dimension and a hash of the
initial weights (``model.weights``, ``training.seed``; before a state is
loaded), or ``fleet.model_family`` when set. With training on
each robot's model moves away from that start; candidates carry this node's
query ``model_version``, the store keeps each keyframe's sender version.

Outgoing keyframes (:meth:`FleetStore.own_keyframe` from the worker, then
:meth:`FleetStore.own_features` from the verification thread once the
features exist) go to ``on_share(SharedKeyframe)`` numbered by the session's message
sequence; the node fills the message (:meth:`FleetStore.to_message`: encoded, and signed with
the key if any) and publishes. Without verification a keyframe is shared at once with its
descriptor only.

State: the per-robot stores and the outgoing keyframes waiting for their
features, under ``_lock`` (the subscription callback adds, the worker queries,
the verification thread completes shares). No rclpy here: messages are taken by their
fields (the wire format: :mod:`airloop_ros.fleet.wire`).
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import threading
from collections import OrderedDict, deque
from typing import Callable

import numpy as np

from airloop_core.index import Match
from airloop_core.index.exact import exact_search
from airloop_core.verification import LocalFeatures
from airloop_ros.fleet.wire import (
    MAX_MODEL_FAMILY_BYTES,
    FleetRejected,
    SharedKeyframe,
    check_robot_id,
    decode,
    encode,
    model_family,
)
from airloop_ros.ros.stats import Stats
from airloop_ros.settings import FleetConfig, ModelConfig, RetrievalConfig, VerificationConfig
from airloop_ros.storage.database import text_too_long

__all__ = ["FleetStore"]

_RETIRED_SESSIONS = 8  # sessions remembered per robot, to tell a replay from a restart
_PENDING_MARGIN = 8  # outgoing keyframes waiting for features: the verification queue plus this


class _Robot:
    """One other robot's keyframes: rows of a descriptor matrix (freed rows reused), oldest out first,
    with the bytes they hold and the newest keyframe id and message sequence of its session."""

    def __init__(self, session: int, dim: int, capacity: int):
        self.session = session
        self.retired: deque[int] = deque(maxlen=_RETIRED_SESSIONS)
        self.capacity = capacity
        self.desc = np.zeros((min(capacity, 64), dim), np.float32)
        self._clear()

    def _clear(self) -> None:
        self.rows: list[SharedKeyframe | None] = []
        self.free: list[int] = []
        self.order: deque[tuple[int, int]] = deque()  # (arrival, row), oldest first
        self.slot: dict[int, int] = {}  # keyframe id -> row
        self.newest = -1
        self.sequence = -1
        self.bytes = 0

    def restart(self, session: int) -> int:
        self.retired.append(self.session)
        self.session = session
        n = len(self.slot)
        self._clear()
        return n

    def __len__(self) -> int:
        return len(self.slot)

    def oldest_arrival(self) -> int | None:
        return self.order[0][0] if self.order else None

    def evict_oldest(self) -> None:
        _, row = self.order.popleft()
        kf = self.rows[row]
        del self.slot[kf.keyframe_id]
        self.rows[row] = None
        self.desc[row] = 0.0
        self.free.append(row)
        self.bytes -= kf.nbytes

    def add(self, kf: SharedKeyframe, arrival: int) -> int:
        """Store ``kf``; how many keyframes left to make room (``capacity``)."""
        evicted = 0
        while len(self.slot) >= self.capacity:
            self.evict_oldest()
            evicted += 1
        if self.free:
            row = self.free.pop()
            self.rows[row] = kf
        else:
            row = len(self.rows)
            if row == len(self.desc):
                grown = np.zeros((min(self.capacity, 2 * row), self.desc.shape[1]), np.float32)
                grown[:row] = self.desc
                self.desc = grown
            self.rows.append(kf)
        self.desc[row] = kf.descriptor
        self.slot[kf.keyframe_id] = row
        self.order.append((arrival, row))
        self.newest = kf.keyframe_id
        self.sequence = max(self.sequence, kf.sequence)
        self.bytes += kf.nbytes
        return evicted


class FleetStore:
    """See the module docstring. ``drop(reason, detail)`` counts refusals (the admission's)."""

    def __init__(self, robot_id: str, dim: int, family: str, *, within_environment: bool = True, top_k: int = 3,
                 min_similarity: float = -1.0, max_per_robot: int = 2000, max_robots: int = 16,
                 share_features: bool = True, await_features: bool = True, pending_size: int = 32,
                 stats: Stats | None = None, drop: Callable[[str, str], None] | None = None,
                 session: int | None = None, key: bytes | None = None, allowed_robots: tuple[str, ...] = (),
                 max_bytes_per_robot: int = 64 << 20, max_bytes: int = 256 << 20,
                 max_stamp_ahead_s: float = 60.0, gate: RetrievalConfig | None = None):
        try:
            self.robot_id = check_robot_id(robot_id)
        except FleetRejected as exc:
            raise ValueError(f"fleet.robot_id: {exc.detail} (the root namespace gives none: set fleet.robot_id "
                             "or run under a namespace)") from None
        if text_too_long(family, MAX_MODEL_FAMILY_BYTES) is not None or not family:
            raise ValueError(f"fleet.model_family must be 1..{MAX_MODEL_FAMILY_BYTES} bytes, got {len(family)} "
                             "characters")
        self.dim = int(dim)
        self.family = family
        self.within_environment = bool(within_environment)
        self.top_k = int(top_k)
        self.min_similarity = float(min_similarity)
        self.gate = gate   # the node's retrieval section (from_config): its min_similarity, read at each query
        self.max_per_robot = int(max_per_robot)
        self.max_robots = int(max_robots)
        self.share_features = bool(share_features)
        self.await_features = bool(await_features)
        self.session = int(secrets.randbits(63) if session is None else session)
        self.stats = stats or Stats()
        self.drop = drop or (lambda reason, detail: self.stats.drop(reason))
        self.on_share: Callable[[SharedKeyframe], None] = lambda kf: None
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self._pending: OrderedDict[int, SharedKeyframe] = OrderedDict()
        self._pending_size = int(pending_size) + _PENDING_MARGIN
        self.key = key or None
        self.allowed = frozenset(allowed_robots)
        if self.allowed and self.robot_id in self.allowed and len(self.allowed) == 1:
            raise ValueError("fleet.allowed_robots names only this robot: no other robot could be heard")
        if not 0 < max_bytes_per_robot <= max_bytes:
            raise ValueError(f"fleet.max_bytes_per_robot ({max_bytes_per_robot}) must be > 0 and <= fleet.max_bytes "
                             f"({max_bytes})")
        self.max_bytes_per_robot = int(max_bytes_per_robot)
        self.max_bytes = int(max_bytes)
        self.max_stamp_ahead_ns = int(max_stamp_ahead_s * 1e9)
        self._arrivals = 0
        self._sequence = 0  # of this node's own shared messages (this session)

    @classmethod
    def from_config(cls, cfg: FleetConfig, model_cfg: ModelConfig, retrieval_cfg: RetrievalConfig,
                    verification_cfg: VerificationConfig, model, stats: Stats, drop) -> "FleetStore":
        """The node's store: ``fleet`` section; the model's name from ``model``; the similarity gate read
        from ``retrieval`` at each query (a runtime parameter); features awaited with verification on."""
        m = model_cfg
        family = cfg.model_family or model_family(model, m.backbone, m.dim, (m.input_height, m.input_width))
        from airloop_ros.fleet.auth import read_key

        key = read_key(os.path.expanduser(cfg.key_file)) if cfg.key_file else None
        allowed = tuple(r.strip() for r in cfg.allowed_robots.split(",") if r.strip())
        for r in allowed:
            try:
                check_robot_id(r)
            except FleetRejected as exc:
                raise ValueError(f"fleet.allowed_robots: {exc.detail}") from None
        return cls(cfg.robot_id, m.dim, family, within_environment=retrieval_cfg.within_environment,
                   top_k=cfg.top_k, max_per_robot=cfg.max_keyframes_per_robot, max_robots=cfg.max_robots,
                   share_features=cfg.share_features, await_features=verification_cfg.enabled,
                   pending_size=verification_cfg.queue_size, stats=stats, drop=drop, key=key,
                   allowed_robots=allowed, max_bytes_per_robot=int(cfg.max_mib_per_robot * 2**20),
                   max_bytes=int(cfg.max_mib * 2**20), max_stamp_ahead_s=cfg.max_stamp_ahead_s,
                   gate=retrieval_cfg)

    @property
    def min_similarity(self) -> float:
        """The similarity a match needs: ``gate.min_similarity`` when a section is given (the node's
        ``retrieval``), else the constructor's."""
        return self.gate.min_similarity if self.gate is not None else self._min_similarity

    @min_similarity.setter
    def min_similarity(self, value: float) -> None:
        self._min_similarity = float(value)

    @property
    def authenticated(self) -> bool:
        return self.key is not None

    # ---------------------------------------------------------------- incoming (subscription callback)
    def receive(self, msg, now_ns: int = 0) -> bool:
        """Check, decode and store one received message; False when refused (counted) or our own.
        ``now_ns``: this node's clock (0: unknown, e.g. sim time before /clock), for the stamp check."""
        self.stats.count("fleet_received")
        if msg.robot_id == self.robot_id and int(msg.session) == self.session:  # our own, echoed: not decoded
            self.stats.count("fleet_own_ignored")
            return False
        try:
            if self.key is not None:
                from airloop_ros.fleet.auth import verify

                if not verify(self.key, msg):  # before anything of it is read, let alone stored
                    raise FleetRejected("fleet_signature_invalid", f"claimed robot_id {str(msg.robot_id)[:64]!r}")
            kf = decode(msg)
            if self.allowed and kf.robot_id not in self.allowed:
                raise FleetRejected("fleet_robot_not_allowed", f"{kf.robot_id!r}")
            if now_ns > 0 and kf.stamp_ns > now_ns + self.max_stamp_ahead_ns:
                raise FleetRejected("fleet_stamp_ahead", f"{kf.robot_id}: keyframe {kf.keyframe_id} stamped "
                                    f"{(kf.stamp_ns - now_ns) * 1e-9:.1f} s ahead of this node's clock")
            return self.add(kf)
        except FleetRejected as exc:
            self.drop(exc.reason, exc.detail)
            return False

    def add(self, kf: SharedKeyframe) -> bool:
        """Store another robot's keyframe (FleetRejected naming why not); False for our own."""
        if kf.robot_id == self.robot_id:
            if kf.session == self.session:
                self.stats.count("fleet_own_ignored")
                return False
            raise FleetRejected("fleet_robot_id_conflict", f"robot_id {kf.robot_id!r} from session {kf.session}")
        if kf.model_family != self.family:
            raise FleetRejected("fleet_model_family_mismatch", f"{kf.robot_id}: {kf.model_family[:80]!r}, "
                                f"this node {self.family!r}")
        if kf.descriptor.shape != (self.dim,):
            raise FleetRejected("fleet_descriptor_dim_mismatch", f"{kf.robot_id}: {kf.descriptor.shape[0]}, "
                                f"this node {self.dim}")
        with self._lock:
            r = self._robots.get(kf.robot_id)
            if r is None:
                if len(self._robots) >= self.max_robots:
                    raise FleetRejected("fleet_too_many_robots", f"{kf.robot_id!r}: already {self.max_robots}")
                r = self._robots[kf.robot_id] = _Robot(kf.session, self.dim, self.max_per_robot)
            elif kf.session != r.session:
                if kf.session in r.retired:
                    raise FleetRejected("fleet_replayed", f"{kf.robot_id}: keyframe {kf.keyframe_id} of "
                                        f"session {kf.session}, which it left")
                self.stats.count("fleet_robot_restarts")
                self.stats.count("fleet_evicted", r.restart(kf.session))
            if kf.keyframe_id in r.slot:
                raise FleetRejected("fleet_duplicate", f"{kf.robot_id}: keyframe {kf.keyframe_id}")
            if kf.keyframe_id <= r.newest:
                raise FleetRejected("fleet_replayed", f"{kf.robot_id}: keyframe {kf.keyframe_id}, newest "
                                    f"{r.newest}")
            # sequence 0: a keyframe not sent through a store (unsequenced); with a key every message is
            if (kf.sequence or self.key is not None) and kf.sequence <= r.sequence:
                raise FleetRejected("fleet_replayed", f"{kf.robot_id}: message {kf.sequence}, last {r.sequence}")
            if kf.nbytes > self.max_bytes_per_robot:
                raise FleetRejected("fleet_too_large", f"{kf.robot_id}: keyframe {kf.keyframe_id} of {kf.nbytes} "
                                    f"bytes")
            self._arrivals += 1
            evicted = r.add(kf, self._arrivals)
            while r.bytes > self.max_bytes_per_robot:   # this robot's bound first, then the fleet's
                r.evict_oldest()
                evicted += 1
            while sum(x.bytes for x in self._robots.values()) > self.max_bytes:
                oldest = min((x for x in self._robots.values() if len(x)), key=lambda x: x.oldest_arrival())
                oldest.evict_oldest()
                evicted += 1
        if evicted:
            self.stats.count("fleet_evicted", evicted)
        self.stats.count("fleet_keyframes")
        return True

    # ---------------------------------------------------------------- queries (worker thread)
    def query(self, descriptor: np.ndarray, env: str) -> list[tuple[Match, SharedKeyframe]]:
        """The ``top_k`` most similar other robots' keyframes (cosine >= min_similarity), best first."""
        q = np.asarray(descriptor, np.float32)
        q = q / max(float(np.linalg.norm(q)), 1e-12)
        found: list[tuple[float, SharedKeyframe]] = []
        with self._lock:
            for r in self._robots.values():
                n = len(r.rows)
                if n == 0:
                    continue
                mask = None
                if self.within_environment or r.free:  # freed rows (evicted) never match
                    mask = np.array([kf is not None and (not self.within_environment or kf.environment == env)
                                     for kf in r.rows], bool)
                    if not mask.any():
                        continue
                # the descriptor index's own exact top-k (airloop_core.index.exact), over this robot's rows
                sims, best = exact_search(r.desc[:n], q, min(self.top_k, n if mask is None else int(mask.sum())),
                                          n, mask)
                found += [(float(v), r.rows[i]) for v, i in zip(sims, best) if v >= self.min_similarity]
        found.sort(key=lambda x: -x[0])
        return [(Match(kf.keyframe_id, kf.stamp_ns * 1e-9, s), kf) for s, kf in found[:self.top_k]]

    # ---------------------------------------------------------------- outgoing
    def own_keyframe(self, keyframe_id: int, stamp_ns: int, frame_id: str, env: str, descriptor: np.ndarray,
                     model_version: int) -> None:
        """An own keyframe (worker thread): shared now, or once its features exist (:meth:`own_features`)."""
        kf = SharedKeyframe(self.robot_id, self.session, int(keyframe_id), int(stamp_ns), frame_id, env,
                            self.family, int(model_version), np.asarray(descriptor, np.float32).copy())
        if not (self.await_features and self.share_features):
            self._share(kf)
            return
        with self._lock:
            self._pending[kf.keyframe_id] = kf
            lost = []
            while len(self._pending) > self._pending_size:
                lost.append(self._pending.popitem(last=False)[1])
        for old in lost:  # its verification never came (queue full, error): shared without features
            self.stats.count("fleet_shared_without_features")
            self._share(old)

    def own_features(self, keyframe_id: int, features: LocalFeatures | None, K: np.ndarray | None) -> None:
        """The verification thread has the keyframe's features (None: none) and K at their image size."""
        with self._lock:
            kf = self._pending.pop(int(keyframe_id), None)
        if kf is None:
            return
        if features is not None and K is not None:
            kf = dataclasses.replace(kf, features=features, K=np.asarray(K, np.float64))
        else:
            self.stats.count("fleet_shared_without_features")
        self._share(kf)

    def _share(self, kf: SharedKeyframe) -> None:
        with self._lock:
            self._sequence += 1
            kf = dataclasses.replace(kf, sequence=self._sequence)
        self.on_share(kf)
        self.stats.count("fleet_shared")

    def to_message(self, kf: SharedKeyframe, msg):
        """``msg`` (an airloop_msgs/SharedKeyframe) filled from ``kf`` and signed with the fleet key if any."""
        encode(kf, msg)
        if self.key is not None:
            from airloop_ros.fleet.auth import sign

            sign(self.key, msg)
        return msg

    # ---------------------------------------------------------------- status
    def view(self) -> dict:
        with self._lock:
            robots = {name: len(r) for name, r in sorted(self._robots.items())}
            stored = sum(r.bytes for r in self._robots.values())
        return {"fleet_robot_id": self.robot_id, "fleet_session": self.session, "fleet_model_family": self.family,
                "fleet_robots": robots, "fleet_authenticated": self.key is not None, "fleet_bytes": stored}
