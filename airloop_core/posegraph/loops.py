"""Loop edges of :class:`.graph.PoseGraph`: checks on the way in, loops waiting for a keyframe not seen
yet (pending), loops the gate cannot check alone waiting for a second loop to vouch for them (held),
and taking a vouched-for loop out again when its voucher then fails the gate.
"""

from __future__ import annotations

from collections import deque

import gtsam
import numpy as np

from airloop_core.geometry import QUAT_TOLERANCE, InvalidPose, as_pose

from .covariance import InvalidCovariance, check_covariance
from .reasons import Rejected

__all__ = ["Loops"]


class Loops:
    """Mixin of :class:`.graph.PoseGraph` (its state is set up there)."""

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

    def _expire_held(self, newest: int) -> None:
        keep = [h for h in self._held if newest - max(h[0], h[1]) <= self.hold_keyframes]
        if len(keep) < len(self._held):
            self.counts["loop_held_expired"] += len(self._held) - len(keep)
        self._held = deque(keep, maxlen=self._held.maxlen)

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
