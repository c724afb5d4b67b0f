"""The descriptor index: its settings, its entries and their edits, the query.

Entries are kept in insertion order ("most recent" means most recently
added); ``ids`` (uint64) and ``stamps`` (float64 s) are parallel arrays
beside the normalised vectors. Each entry also has a "slot" (its faiss id,
see :mod:`.structure`). The search itself is :mod:`.exclusion` (which entries
are eligible), then :mod:`.exact` or :mod:`.approximate`; building the
approximate structure is :mod:`.background_build`, saving :mod:`.persistence`.

Thread safety: every public method takes this object's re-entrant lock; the
builder thread takes it only to copy a chunk and to swap.
"""

from __future__ import annotations

import numbers
import threading
from typing import NamedTuple

import numpy as np

from .approximate import ApproximateSearch
from .background_build import BackgroundBuild
from .checks import as_ids, positive_int, prepare
from .exact import exact_search
from .exclusion import eligible
from .persistence import IndexState
from .structure import APPROX_KINDS, DEFAULT_REBUILD_FRACTION, default_pq_m


class Match(NamedTuple):
    """One query result."""

    id: int
    stamp: float
    similarity: float


class DescriptorIndex(ApproximateSearch, BackgroundBuild, IndexState):
    """Cosine nearest-neighbour index over (id, stamp, descriptor) entries."""

    def __init__(
        self,
        dim: int,
        exact: bool | None = True,
        *,
        normalize: bool = True,
        approx: str = "ivf_fastscan",
        approx_threshold: int = 16384,
        nprobe: int | None = None,
        rerank: int = 100,
        nlist: int | None = None,
        pq_m: int | None = None,
        retrain_growth: float | None = 4.0,
        hnsw_m: int = 16,
        ef_construction: int = 80,
        ef_search: int = 128,
        background: bool = True,
        rebuild_fraction: float | None = None,
    ):
        self.dim = positive_int("dim", dim)
        if exact is not None and not isinstance(exact, (bool, np.bool_, numbers.Integral)):
            raise ValueError(f"exact must be True, False or None (auto), got {exact!r}")
        self.exact = None if exact is None else bool(exact)
        if approx not in APPROX_KINDS:
            raise ValueError(f"approx must be one of {APPROX_KINDS}, got {approx!r}")
        self.approx = approx
        self.approx_threshold = positive_int("approx_threshold", approx_threshold)
        self.nprobe = None if nprobe is None else positive_int("nprobe", nprobe)
        self.rerank = positive_int("rerank", rerank)
        self.nlist = None if nlist is None else positive_int("nlist", nlist)
        self.pq_m = default_pq_m(self.dim) if pq_m is None else positive_int("pq_m", pq_m)
        if self.dim % self.pq_m:
            raise ValueError(f"pq_m must divide dim {self.dim}, got {self.pq_m}")
        if retrain_growth is not None and (
            not isinstance(retrain_growth, numbers.Real) or not np.isfinite(retrain_growth) or retrain_growth <= 1
        ):
            raise ValueError(f"retrain_growth must be a number > 1 or None, got {retrain_growth!r}")
        self.retrain_growth = None if retrain_growth is None else float(retrain_growth)
        self.hnsw_m = positive_int("hnsw_m", hnsw_m)
        self.ef_construction = positive_int("ef_construction", ef_construction)
        self.ef_search = positive_int("ef_search", ef_search)
        if not isinstance(background, (bool, np.bool_)):
            raise ValueError(f"background must be True or False, got {background!r}")
        self.background = bool(background)
        if rebuild_fraction is None:
            rebuild_fraction = DEFAULT_REBUILD_FRACTION.get(approx, 0.05)
        if (
            isinstance(rebuild_fraction, bool)
            or not isinstance(rebuild_fraction, numbers.Real)
            or not 0 < rebuild_fraction <= 1
        ):
            raise ValueError(f"rebuild_fraction must be a number in (0, 1], got {rebuild_fraction!r}")
        self.rebuild_fraction = float(rebuild_fraction)
        self.normalize = bool(normalize)
        self._lock = threading.RLock()
        self._init_build()
        self._reset()

    def _reset(self) -> None:
        # Capacity-growing buffers: one-at-a-time adds stay O(1) amortised.
        self._vecs = np.empty((0, self.dim), dtype=np.float32)
        self._ids = np.empty(0, dtype=np.uint64)
        self._stamps = np.empty(0, dtype=np.float64)
        self._slots = np.empty(0, dtype=np.int64)  # faiss id of each entry, increasing with position
        self._n = 0
        self._next_slot = 0
        self._ids_sorted = True  # strictly increasing: id lookups by bisection
        self._stamps_sorted = True  # non-decreasing: time exclusion is a prefix
        self._reset_structure()
        self._reset_build_log()

    # ------------------------------------------------------------------ input
    def _grow(self, extra: int) -> None:
        need = self._n + extra
        if need > len(self._ids):
            # x1.5: the float buffer dominates memory; doubling would leave up
            # to half of a large database's vectors allocated but unused.
            cap = max(need, len(self._ids) + len(self._ids) // 2, 16)
            n = self._n
            vecs = np.empty((cap, self.dim), dtype=np.float32)
            vecs[:n] = self._vecs[:n]
            ids = np.empty(cap, dtype=np.uint64)
            ids[:n] = self._ids[:n]
            stamps = np.empty(cap, dtype=np.float64)
            stamps[:n] = self._stamps[:n]
            slots = np.empty(cap, dtype=np.int64)
            slots[:n] = self._slots[:n]
            self._vecs, self._ids, self._stamps, self._slots = vecs, ids, stamps, slots

    def add(self, ids, descriptors, stamps) -> None:
        """Append entries: ``ids`` (n,) unique non-negative ints, ``descriptors``
        (n, dim), ``stamps`` (n,) float seconds. A single entry may be given as
        scalars and a (dim,) vector. Nothing is added if any check fails.

        The call that brings the index to its switch size (or grows it
        ``retrain_growth`` times past the last IVF build) starts a build of the
        approximate index (in the background unless ``background=False``)."""
        with self._lock:
            self._add(ids, descriptors, stamps)

    def _add(self, ids, descriptors, stamps) -> None:
        id_arr = as_ids(ids)
        n = len(id_arr)
        st = np.atleast_1d(np.asarray(stamps))
        if st.shape != (n,):
            raise ValueError(f"stamps must have shape ({n},) to match ids, got {np.shape(stamps)}")
        if not (np.issubdtype(st.dtype, np.floating) or np.issubdtype(st.dtype, np.integer)) or st.dtype == bool:
            raise TypeError(f"stamps must be float seconds, got dtype {st.dtype}")
        st = st.astype(np.float64)
        if not np.isfinite(st).all():
            raise ValueError("stamps contain NaN or inf")
        vec = prepare(descriptors, n, "descriptors", self.dim, self.normalize)
        if n == 0:
            return
        if len(np.unique(id_arr)) != n:
            raise ValueError("ids contain duplicates within this add")
        increasing = n == 1 or bool((id_arr[1:] > id_arr[:-1]).all())
        if self._n:
            old = self._ids[: self._n]
            # Fast path for the usual increasing frame ids; full check otherwise.
            if id_arr.min() <= old.max():
                dup = np.isin(id_arr, old)
                if dup.any():
                    raise ValueError(f"id {int(id_arr[dup][0])} is already in the index")
                increasing = False
        stamps_up = bool((st[1:] >= st[:-1]).all()) and (self._n == 0 or st[0] >= self._stamps[self._n - 1])
        self._grow(n)
        a, b = self._n, self._n + n
        self._vecs[a:b] = vec
        self._ids[a:b] = id_arr
        self._stamps[a:b] = st
        self._slots[a:b] = np.arange(self._next_slot, self._next_slot + n, dtype=np.int64)
        self._next_slot += n
        self._n = b
        self._ids_sorted &= increasing
        self._stamps_sorted &= stamps_up
        if self._struct is not None:
            self._struct.add(vec, self._slots[a:b])
        self._maybe_build()

    # ------------------------------------------------------------------ read
    def __len__(self) -> int:
        return self._n

    def ids(self) -> np.ndarray:
        """Copy of the ids in insertion order (uint64)."""
        with self._lock:
            return self._ids[: self._n].copy()

    def stamps(self) -> np.ndarray:
        """Copy of the stamps in insertion order (float64)."""
        with self._lock:
            return self._stamps[: self._n].copy()

    def descriptors(self) -> np.ndarray:
        """Copy of the stored (normalised) vectors, (n, dim) float32, insertion order."""
        with self._lock:
            return self._vecs[: self._n].copy()

    def similarities(self, descriptor, ids) -> np.ndarray:
        """Cosine of ``descriptor`` with the stored vectors of ``ids`` (each must be present), (n,) float32."""
        q = np.asarray(descriptor, np.float32).reshape(-1)
        if q.size != self.dim:
            raise ValueError(f"descriptor has {q.size} values, the index {self.dim}")
        q = q / max(float(np.linalg.norm(q)), 1e-12)
        with self._lock:
            return (self._vecs[self._positions(ids)] @ q).astype(np.float32)

    def _positions(self, ids, name: str = "ids") -> np.ndarray:
        """Positions of ``ids`` (each must be present)."""
        arr = as_ids(ids)
        n = self._n
        have = self._ids[:n]
        if arr.size == 0:
            return np.empty(0, dtype=np.int64)
        if self._ids_sorted:
            order = None
            sorted_ids = have
        else:
            order = np.argsort(have, kind="stable")
            sorted_ids = have[order]
        pos = np.searchsorted(sorted_ids, arr)
        ok = pos < n
        ok[ok] = sorted_ids[pos[ok]] == arr[ok]
        if not ok.all():
            raise KeyError(f"{name}: id {int(arr[~ok][0])} is not in the index")
        if order is not None:
            pos = order[pos]
        return pos.astype(np.int64)

    # ----------------------------------------------------------------- query
    def query(
        self,
        descriptor,
        k: int = 1,
        min_similarity: float | None = None,
        exclude_recent_s: float | None = None,
        exclude_recent_n: int | None = None,
        now_stamp: float | None = None,
    ) -> list[Match]:
        """Best-first list of up to ``k`` ``Match(id, stamp, similarity)``.

        Excluded (never returned): the ``exclude_recent_n`` most recently added
        entries, and entries with ``now_stamp - stamp <= exclude_recent_s``
        (this includes entries stamped after ``now_stamp``). ``now_stamp``
        defaults to the stamp of the most recently added entry. The k best
        among the remaining entries are returned (in approximate mode: the k
        best of the shortlist plus the delta set, with exact similarities);
        those below ``min_similarity`` (cosine) are dropped.
        """
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        if min_similarity is not None and (not isinstance(min_similarity, numbers.Real) or np.isnan(min_similarity)):
            raise ValueError(f"min_similarity must be a number, got {min_similarity!r}")
        q = prepare(descriptor, 1, "descriptor", self.dim, self.normalize)[0]
        with self._lock:
            if self._n == 0:
                return []
            cut, mask = eligible(self._stamps[: self._n], self._stamps_sorted, exclude_recent_s, exclude_recent_n,
                                 now_stamp)
            n_eligible = cut if mask is None else int(mask.sum())
            if n_eligible == 0:
                return []
            kk = min(int(k), n_eligible)
            if self._struct is None:
                sims, pos = exact_search(self._vecs[: self._n], q, kk, cut, mask)
            else:
                sims, pos = self._approx_search(q, kk, cut, mask, n_eligible)
            if min_similarity is not None:
                keep = sims >= float(min_similarity)
                sims, pos = sims[keep], pos[keep]
            return [
                Match(int(self._ids[p]), float(self._stamps[p]), float(s)) for p, s in zip(pos.tolist(), sims.tolist())
            ]

    # ---------------------------------------------------------- re-embedding
    def update_descriptors(self, ids, descriptors) -> None:
        """Replace the vectors of some entries (a re-embedded slice).

        ``ids`` must all be present; ``descriptors`` is (len(ids), dim). Nothing
        changes if a check fails. IVF kinds re-assign just these entries to
        the existing cells (quantizer not retrained); with HNSW they join the
        delta set (scored exactly) until the next rebuild.
        """
        with self._lock:
            id_arr = as_ids(ids)
            vec = prepare(descriptors, len(id_arr), "descriptors", self.dim, self.normalize)
            if len(np.unique(id_arr)) != len(id_arr):
                raise ValueError("ids contain duplicates within this update")
            pos = self._positions(id_arr)
            if len(pos) == 0:
                return
            self._vecs[pos] = vec
            slots = self._slots[pos]
            self._note_update(slots)
            st = self._struct
            if st is None:
                return
            if st.in_place:
                st.update(vec, slots)
            else:
                self._set_stale(np.union1d(self._stale, slots))
                self._maybe_build()

    def remove(self, ids) -> None:
        """Delete entries by id (all must be present; nothing changes if one is
        not). The rest keep their order. IVF kinds delete in place; HNSW
        filters them out until the next rebuild; an approximate index that
        falls below its training size is dropped (exact search)."""
        with self._lock:
            id_arr = as_ids(ids)
            if len(np.unique(id_arr)) != len(id_arr):
                raise ValueError("ids contain duplicates within this remove")
            pos = self._positions(id_arr)
            if len(pos) == 0:
                return
            n = self._n
            keep = np.ones(n, dtype=bool)
            keep[pos] = False
            gone = np.sort(self._slots[pos])
            m = int(keep.sum())
            self._vecs[:m] = self._vecs[:n][keep]
            self._ids[:m] = self._ids[:n][keep]
            self._stamps[:m] = self._stamps[:n][keep]
            self._slots[:m] = self._slots[:n][keep]
            self._n = m
            self._note_removal(gone)
            size = self.switch_size()
            if size is None or m < size:
                self._abandon_build()
                self._drop_structure()
                return
            if self._struct is not None:
                self._struct.remove(gone)
                self._set_stale(np.setdiff1d(self._stale, gone, assume_unique=True))
                self._maybe_build()
