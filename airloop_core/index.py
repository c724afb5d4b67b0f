"""Descriptor index for loop-closure candidates: cosine top-k with temporal exclusion.

Vectors are L2-normalised float32 and compared by inner product, so the
similarity is the cosine ``s = <q, x> / (|q| |x|)`` in [-1, 1].

Storage and modes
-----------------
The normalised float vectors are kept once, in insertion order, in this
object (they are needed anyway: for saving, for re-embedding, for rebuilding
an approximate index and for the exact re-rank below). Search runs in one of
two modes:

* exact: a brute-force scan of the stored vectors (numpy matrix-vector
  product, which is faster single-threaded than ``faiss.IndexFlatIP``).
* approximate: a faiss index over the same vectors proposes a shortlist of
  ``rerank`` candidates, which are then re-scored with the stored float
  vectors, so every returned similarity is the exact cosine and the order of
  the returned entries is exact; only membership of the top-k is approximate.

``exact`` chooses between them: ``True`` (default, backward compatible):
always exact. ``False``: approximate as soon as the approximate index can be
built. ``None`` ("auto"): exact while the index holds fewer than
``approx_threshold`` entries, approximate from there on.

Which approximate index (``approx``)
-------------------------------------
``"ivf_fastscan"`` (default: IVF cells over 4-bit product-quantiser codes,
scanned with faiss's SIMD fast-scan), ``"hnsw_sq"`` (an HNSW graph over 8-bit
scalar-quantised copies), ``"hnsw"`` (the graph over float copies),
``"ivf_pq"`` and ``"ivf_flat"``; ``bench/bench_index.py`` measures them side
by side (results in ``docs/results/index/``). Loop-closure descriptors are
many small tight clusters (the views of one place) with little large-scale
structure, so a query's true neighbours land in many IVF cells and the cells
probed must be a fixed FRACTION of the map, not a fixed count, for recall to
hold as it grows. Fast-scan makes that affordable: its codes are a few bytes
and scanned from lookup tables held in SIMD registers, so a quarter of the
cells (the kind's default ``nprobe``) is scanned in about the time an HNSW
walk takes, and, unlike a graph over such clusters, recall does not fall as
the map grows. It also builds in seconds where a graph takes minutes, so its
rebuilds are cheap. The codes only have to find the shortlist: the re-rank
scores with the stored floats. The graphs remain for those who prefer them;
``hnsw_m`` 16 with ``ef_construction`` 80 is their measured trade. IVF-PQ
(8-bit codes) and IVF-flat edit in place and probe 32 cells by default.

Background build
----------------
Building the approximate structure (the switch from exact, an IVF retrain
after ``retrain_growth`` times more entries, an HNSW rebuild) runs in a
daemon thread when ``background=True`` (default), so the ``add`` that crosses
the size returns at once. The builder copies the vectors in chunks under
this object's lock and feeds faiss outside it (faiss releases the GIL); it
then catches up with the entries added meanwhile and, holding the lock for
the last few, swaps the new structure in. Until then queries use the
previous structure (or the exact scan): no query ever waits for a build. Edits
made during the build are logged and applied at the swap: removed entries
are dropped from the new structure, descriptors updated after their chunk
was copied are re-assigned (IVF) or enter the delta set (HNSW). ``close()``
stops a build; ``wait_built()`` waits for one. With ``background=False`` the
same build runs inside the calling ``add``.

Delta set (append-only kinds: the graphs and fast-scan)
-------------------------------------------------------
A faiss HNSW graph cannot delete or move a vector, and a fast-scan index
loses entries added after a deletion (faiss 1.16.1; a test pins it), so
neither is edited. An entry whose descriptor changed since it entered the
structure (re-embedding) is "stale": the structure's copy is ignored and the
entry is scored exactly, as a small exact scan merged with the structure's
shortlist. Removed entries stay in the structure and are filtered out of its
answers. When stale plus removed entries exceed
``rebuild_fraction`` of the index (default 1 % for fast-scan, whose rebuild
takes seconds, 5 % for a graph), a background rebuild starts; until it is
swapped in, results stay exactly correct (only slower as the delta grows).

Training an IVF quantizer needs enough vectors: ``39 * nlist`` (faiss's own
minimum for a well-trained k-means), with ``nlist >= 16``, and for PQ
``39 * 256`` (one 8-bit codebook per sub-vector). Below that size the index
stays exact whatever ``exact`` says (``mode`` tells which one is active) and
switches when enough entries have arrived. The cell count follows the size
(about ``sqrt(n)``, a power of two, at most 4096).

Approximate search uses the L2 metric internally: for unit vectors
``|q - x|^2 = 2 - 2 cos``, so the ranking is the cosine ranking, and L2 is
what IVF k-means and PQ residual coding are designed for.

Entries and exclusion
---------------------
Entries are kept in insertion order ("most recent" means most recently
added); ``ids`` (uint64) and ``stamps`` (float64 s) are parallel arrays. Each
entry also has a "slot" (its faiss id), increasing with position and never
reused, so a structure built earlier still names entries after removals.
Temporal exclusion (to skip the trivially similar frames just before the
query) is applied inside the search (a range or bitmap ID selector in
faiss, a mask in the exact scan), so the search returns the best among the
ELIGIBLE entries. When the approximate search finds fewer eligible entries
than asked for (a small or scattered eligible set), the query falls back to
an exact scan of the eligible entries, so exclusion never starves the
result.

Input descriptors are normalised by default (``normalize=True``; the
reference network's descriptors are not unit length and every comparison is
a cosine). With ``normalize=False`` vectors whose norm differs from 1 by more
than ``1e-3`` are refused. Zero, NaN or inf vectors are always refused.

Thread safety: every public method takes this object's re-entrant lock; the
builder thread takes it only to copy a chunk and to swap.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import threading
import time
import weakref
from typing import NamedTuple

import faiss
import numpy as np

_NORM_TOL = 1e-3
APPROX_KINDS = ("ivf_fastscan", "hnsw_sq", "hnsw", "ivf_pq", "ivf_flat")
GRAPH_KINDS = ("hnsw_sq", "hnsw")  # faiss HNSW: no deletion, the delta set instead
# Kinds never edited in place: the delta set and filtered removals instead. faiss's HNSW
# cannot delete; its IVF fast-scan deletes, but entries added to a list after a deletion
# are then often not found again (faiss 1.16.1; test_index_approx pins it), so it is only
# ever appended to.
APPEND_ONLY_KINDS = GRAPH_KINDS + ("ivf_fastscan",)
# faiss warns below 39 training points per centroid: the k-means is poorly fed.
_POINTS_PER_CENTROID = 39
_MIN_NLIST = 16
_MAX_NLIST = 4096
_PQ_BITS = 8
# IVF fast-scan: 4-bit PQ codes (16 centroids per sub-vector), scanned with SIMD lookup tables.
_FASTSCAN_BITS = 4
# IVF fast-scan probes this fraction of its cells by default: its scan is cheap enough that
# recall, not time, decides, and the fraction (not a count) keeps recall as the map grows.
_FASTSCAN_PROBE_FRACTION = 4
_DEFAULT_NPROBE = 32
# Stale + removed share that starts a rebuild of an append-only kind: fast-scan rebuilds in
# seconds, so its delta set is kept small; a graph rebuild costs minutes.
_DEFAULT_REBUILD_FRACTION = {"ivf_fastscan": 0.01, "hnsw_sq": 0.05, "hnsw": 0.05}
# k-means on a sample of this many points per centroid: bounded train time.
_TRAIN_POINTS_PER_CENTROID = 64
# HNSW-SQ: the 8-bit scalar quantiser's per-dimension ranges from this many vectors.
_SQ_TRAIN_POINTS = 65536
# Rows copied per lock hold while building: short holds, few round trips.
_BUILD_CHUNK = 8192
# The builder swaps once at most this many entries arrived since its last
# chunk (they are added under the lock); more: another catch-up round first.
_SWAP_TAIL = 64


class Match(NamedTuple):
    """One query result."""

    id: int
    stamp: float
    similarity: float


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _default_pq_m(dim: int) -> int:
    """Sub-vectors of about 8 dimensions: the largest divisor of dim <= dim / 8."""
    top = max(1, dim // 8)
    return max(m for m in range(1, top + 1) if dim % m == 0)


def _fastscan_m(dim: int) -> int:
    """Sub-vectors of about 4 dimensions (4-bit codes: as many bytes as an 8-bit PQ of dim / 8)."""
    top = max(1, dim // 4)
    return max(m for m in range(1, top + 1) if dim % m == 0)


class _Growing:
    """An int64 array appended to in O(1) amortised (the HNSW label table)."""

    def __init__(self):
        self._a = np.empty(0, dtype=np.int64)
        self.n = 0

    def extend(self, values: np.ndarray) -> None:
        need = self.n + len(values)
        if need > len(self._a):
            grown = np.empty(max(need, len(self._a) * 3 // 2, 16), dtype=np.int64)
            grown[: self.n] = self._a[: self.n]
            self._a = grown
        self._a[self.n : need] = values
        self.n = need

    @property
    def values(self) -> np.ndarray:
        return self._a[: self.n]


class _Structure:
    """One built approximate index over entries named by slot.

    IVF kinds use the slots as faiss ids; ``ivf_flat`` and ``ivf_pq`` edit in
    place. HNSW numbers its vectors 0, 1, ... in insertion order; ``labels``
    maps them to slots (kept increasing: entries are added in slot order). The
    append-only kinds' edits are the owner's delta set, and their removed
    entries stay in the structure, filtered out of its answers (``dead``
    counts them)."""

    def __init__(self, kind: str, index, nlist: int):
        self.kind = kind
        self.index = index
        self.nlist = nlist
        self.labels = _Growing() if kind in GRAPH_KINDS else None
        self.in_place = kind not in APPEND_ONLY_KINDS
        self.dead = 0  # vectors of an append-only structure whose entry was removed

    def add(self, vec: np.ndarray, slots: np.ndarray) -> None:
        if len(slots) == 0:
            return
        if self.labels is None:
            self.index.add_with_ids(vec, np.ascontiguousarray(slots, dtype=np.int64))
        else:
            self.index.add(vec)
            self.labels.extend(slots)

    def remove(self, slots: np.ndarray) -> None:
        if len(slots) == 0:
            return
        if self.in_place:
            self.index.remove_ids(np.ascontiguousarray(slots, dtype=np.int64))
        elif self.labels is None:
            self.dead += len(slots)  # present entries are all in the structure after the swap
        else:
            labels = self.labels.values
            at = np.searchsorted(labels, slots)
            ok = at < len(labels)
            ok[ok] = labels[at[ok]] == slots[ok]
            self.dead += int(ok.sum())

    def update(self, vec: np.ndarray, slots: np.ndarray) -> None:
        """In-place kinds only: re-assign these entries to the (fixed) cells."""
        self.remove(slots)
        self.add(vec, slots)

    def range_selector(self, max_slot: int):
        """Selector for entries with slot <= max_slot."""
        if self.labels is None:
            return faiss.IDSelectorRange(0, max_slot + 1)
        return faiss.IDSelectorRange(0, int(np.searchsorted(self.labels.values, max_slot, side="right")))

    def found_slots(self, found: np.ndarray) -> np.ndarray:
        found = found[found >= 0]
        return found if self.labels is None else self.labels.values[found]


@contextlib.contextmanager
def _current(ref: weakref.ref, epoch: int):
    """The builder's view of its index: the owner, locked, while ``epoch`` is still its build;
    None when the owner is gone or has abandoned that build."""
    owner = ref()
    if owner is None:
        yield None
        return
    with owner._lock:
        yield owner if epoch == owner._epoch else None


class DescriptorIndex:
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
        self.dim = _positive_int("dim", dim)
        if exact is not None and not isinstance(exact, (bool, np.bool_, numbers.Integral)):
            raise ValueError(f"exact must be True, False or None (auto), got {exact!r}")
        self.exact = None if exact is None else bool(exact)
        if approx not in APPROX_KINDS:
            raise ValueError(f"approx must be one of {APPROX_KINDS}, got {approx!r}")
        self.approx = approx
        self.approx_threshold = _positive_int("approx_threshold", approx_threshold)
        self.nprobe = None if nprobe is None else _positive_int("nprobe", nprobe)
        self.rerank = _positive_int("rerank", rerank)
        self.nlist = None if nlist is None else _positive_int("nlist", nlist)
        self.pq_m = _default_pq_m(self.dim) if pq_m is None else _positive_int("pq_m", pq_m)
        if self.dim % self.pq_m:
            raise ValueError(f"pq_m must divide dim {self.dim}, got {self.pq_m}")
        if retrain_growth is not None and (
            not isinstance(retrain_growth, numbers.Real) or not np.isfinite(retrain_growth) or retrain_growth <= 1
        ):
            raise ValueError(f"retrain_growth must be a number > 1 or None, got {retrain_growth!r}")
        self.retrain_growth = None if retrain_growth is None else float(retrain_growth)
        self.hnsw_m = _positive_int("hnsw_m", hnsw_m)
        self.ef_construction = _positive_int("ef_construction", ef_construction)
        self.ef_search = _positive_int("ef_search", ef_search)
        if not isinstance(background, (bool, np.bool_)):
            raise ValueError(f"background must be True or False, got {background!r}")
        self.background = bool(background)
        if rebuild_fraction is None:
            rebuild_fraction = _DEFAULT_REBUILD_FRACTION.get(approx, 0.05)
        if (
            isinstance(rebuild_fraction, bool)
            or not isinstance(rebuild_fraction, numbers.Real)
            or not 0 < rebuild_fraction <= 1
        ):
            raise ValueError(f"rebuild_fraction must be a number in (0, 1], got {rebuild_fraction!r}")
        self.rebuild_fraction = float(rebuild_fraction)
        self.normalize = bool(normalize)
        self._lock = threading.RLock()
        self._built_cond = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self._epoch = 0  # bumped to abandon a build in flight
        self._building: int | None = None  # epoch of the build in flight
        self._closed = False
        # {"n", "nlist", "train_s", "add_s", "wall_s", "background", "stale_at_swap"}
        # of the last build, or None.
        self.last_build: dict | None = None
        self.build_error: str | None = None  # a failed build: stays exact, says why
        self.builds = 0  # structures swapped in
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
        self._struct: _Structure | None = None  # None: exact mode
        self._stale = np.empty(0, dtype=np.int64)  # sorted slots scored exactly (the delta set)
        self._delta_vecs = np.empty((0, self.dim), dtype=np.float32)  # their vectors, same order
        self._delta_pos = np.empty(0, dtype=np.int64)  # their positions, same order
        self._built_at = 0  # entries when the current structure's build started
        self._update_seq = 0  # counts descriptor updates (orders them against a build's copies)
        self._log_updates: list[tuple[np.ndarray, int]] = []  # during a build: (slots, seq)
        self._log_removes: list[np.ndarray] = []

    # ------------------------------------------------------------ properties
    @property
    def mode(self) -> str:
        """The search now in use: ``"exact"`` or the approximate kind."""
        return "exact" if self._struct is None else self.approx

    @property
    def _approx(self):
        """The faiss index in use (None in exact mode)."""
        return None if self._struct is None else self._struct.index

    @property
    def building(self) -> bool:
        """True while a build is in flight."""
        return self._building is not None

    @property
    def delta_size(self) -> int:
        """Entries scored exactly beside the approximate structure (HNSW's stale entries)."""
        return len(self._stale) if self._struct is not None else 0

    def min_train_size(self) -> int:
        """Fewest entries the approximate kind can be built from."""
        if self.approx in GRAPH_KINDS:
            return 1
        need = _POINTS_PER_CENTROID * (self.nlist or _MIN_NLIST)
        if self.approx == "ivf_pq":
            need = max(need, _POINTS_PER_CENTROID * (1 << _PQ_BITS))
        elif self.approx == "ivf_fastscan":
            need = max(need, _POINTS_PER_CENTROID * (1 << _FASTSCAN_BITS))
        return need

    def nprobe_for(self, nlist: int) -> int:
        """IVF cells probed per query with ``nlist`` cells: ``nprobe`` when set, else the
        kind's default (a quarter of the cells for fast-scan, 32 for the others)."""
        if self.nprobe is not None:
            want = self.nprobe
        elif self.approx == "ivf_fastscan":
            want = -(-nlist // _FASTSCAN_PROBE_FRACTION)
        else:
            want = _DEFAULT_NPROBE
        return max(1, min(want, nlist))

    def switch_size(self) -> int | None:
        """Entries from which the approximate index is used (None: never)."""
        if self.exact:
            return None
        want = 0 if self.exact is False else self.approx_threshold
        return max(want, self.min_train_size())

    def _nlist_for(self, n: int) -> int:
        if self.nlist is not None:
            return self.nlist
        target = 2 ** round(math.log2(max(math.sqrt(n), 1.0)))
        fed = 2 ** int(math.log2(max(n // _POINTS_PER_CENTROID, 1)))
        return int(max(_MIN_NLIST, min(target, fed, _MAX_NLIST)))

    # ------------------------------------------------------------------ build
    def _build_due(self) -> bool:
        size = self.switch_size()
        if size is None or self._n < size:
            return False
        st = self._struct
        if st is None:
            return True
        if (
            st.labels is None
            and self.nlist is None
            and self.retrain_growth is not None
            and self._n >= self.retrain_growth * self._built_at
        ):
            return True  # IVF with an automatic cell count: more entries, more cells
        return not st.in_place and len(self._stale) + st.dead > self.rebuild_fraction * self._n

    def _maybe_build(self) -> None:
        """Start a build when one is due (caller holds the lock)."""
        if self._building is not None or self._closed or self.build_error is not None or not self._build_due():
            return
        self._epoch += 1
        self._building = self._epoch
        self._log_updates, self._log_removes = [], []
        if self.background:
            self._thread = threading.Thread(
                target=DescriptorIndex._build, args=(weakref.ref(self), self._epoch), name="descriptor-index-build",
                daemon=True,
            )
            self._thread.start()
        else:
            DescriptorIndex._build(weakref.ref(self), self._epoch)

    def _abandon_build(self) -> None:
        """Forget a build in flight (caller holds the lock); its thread stops at its next check."""
        if self._building is not None:
            self._epoch += 1
            self._building = None
            self._log_updates, self._log_removes = [], []
            self._built_cond.notify_all()

    def _new_faiss_index(self, n: int):
        if self.approx in GRAPH_KINDS:
            if self.approx == "hnsw":
                index = faiss.IndexHNSWFlat(self.dim, self.hnsw_m, faiss.METRIC_L2)
            else:
                index = faiss.IndexHNSWSQ(self.dim, faiss.ScalarQuantizer.QT_8bit, self.hnsw_m, faiss.METRIC_L2)
            index.hnsw.efConstruction = self.ef_construction
            index.hnsw.efSearch = self.ef_search
            return index, 0
        nlist = self._nlist_for(n)
        quantizer = faiss.IndexFlatL2(self.dim)
        if self.approx == "ivf_flat":
            index = faiss.IndexIVFFlat(quantizer, self.dim, nlist, faiss.METRIC_L2)
        elif self.approx == "ivf_fastscan":
            index = faiss.IndexIVFPQFastScan(quantizer, self.dim, nlist, _fastscan_m(self.dim), _FASTSCAN_BITS,
                                             faiss.METRIC_L2)
        else:
            index = faiss.IndexIVFPQ(quantizer, self.dim, nlist, self.pq_m, _PQ_BITS, faiss.METRIC_L2)
        index.cp.max_points_per_centroid = _TRAIN_POINTS_PER_CENTROID
        return index, nlist

    @staticmethod
    def _build(ref: weakref.ref, epoch: int) -> None:
        """Build a structure from the entries now stored, catch up, swap in.

        Runs in the builder thread (or inline without ``background``); holds
        the lock only to copy chunks and for the final catch-up and swap. It
        holds the index only by weak reference between steps, so an index
        dropped by its owner stops building at its next chunk."""
        t0 = time.perf_counter()
        background = True
        try:
            with _current(ref, epoch) as owner:
                if owner is None:
                    return
                background = owner.background
                n0 = owner._n
                todo = owner._slots[:n0].copy()
                kind = owner.approx
                index, nlist = owner._new_faiss_index(n0)
                train = None
                if nlist or kind == "hnsw_sq":
                    # a training sample, copied now (the rows may move later)
                    m = min(n0, nlist * _TRAIN_POINTS_PER_CENTROID if nlist else _SQ_TRAIN_POINTS)
                    rows = np.sort(np.random.default_rng(1234).choice(n0, m, replace=False)) if m < n0 else None
                    train = owner._vecs[:n0].copy() if rows is None else owner._vecs[rows]
            del owner
            if train is not None:
                index.train(train)
                del train
            t1 = time.perf_counter()
            st = _Structure(kind, index, nlist)
            copies: list[tuple[int, int]] = []  # (largest slot of a chunk, update seq when it was copied)
            built_upto = -1
            while True:
                for a in range(0, len(todo), _BUILD_CHUNK):
                    with _current(ref, epoch) as owner:
                        if owner is None:
                            return
                        vec, slots = owner._copy_slots(todo[a : a + _BUILD_CHUNK])
                        copies.append((int(todo[min(a + _BUILD_CHUNK, len(todo)) - 1]), owner._update_seq))
                    del owner
                    st.add(vec, slots)  # outside the lock: faiss releases the GIL
                if len(todo):
                    built_upto = int(todo[-1])
                with _current(ref, epoch) as owner:
                    if owner is None:
                        return
                    n = owner._n
                    newer = owner._slots[int(np.searchsorted(owner._slots[:n], built_upto, side="right")) : n]
                    if len(newer) > _SWAP_TAIL:
                        todo = newer.copy()
                        del owner
                        continue
                    st.add(owner._vecs[n - len(newer) : n], newer)
                    if len(newer):
                        copies.append((int(newer[-1]), owner._update_seq))
                    owner._swap(st, copies, n0, nlist, t0, t1)
                    return
        except Exception as exc:  # a build that cannot finish leaves exact search in place
            with _current(ref, epoch) as owner:
                if owner is not None:
                    owner.build_error = f"{type(exc).__name__}: {exc}"
                    owner._building = None
                    owner._built_cond.notify_all()
            if not background:
                raise

    def _copy_slots(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(vectors, slots) of those of ``slots`` still present (caller holds the lock)."""
        n = self._n
        pos = np.searchsorted(self._slots[:n], slots)
        ok = pos < n
        ok[ok] = self._slots[pos[ok]] == slots[ok]
        return self._vecs[pos[ok]], slots[ok]

    def _swap(self, st: _Structure, copies, n0: int, nlist: int, t0: float, t1: float) -> None:
        """Install ``st`` after applying the edits logged during its build (caller holds the lock)."""
        n = self._n
        if self._log_removes:
            st.remove(np.unique(np.concatenate(self._log_removes)))
        if not st.in_place:
            st.dead = st.index.ntotal - n  # exact: every present entry was added once
        stale = np.empty(0, dtype=np.int64)
        if self._log_updates and copies:
            slots = np.concatenate([s for s, _ in self._log_updates])
            seqs = np.concatenate([np.full(len(s), q, dtype=np.int64) for s, q in self._log_updates])
            chunk_max = np.array([c for c, _ in copies], dtype=np.int64)
            chunk_seq = np.array([q for _, q in copies], dtype=np.int64)
            # an update after its slot's chunk was copied: the structure holds the old vector
            at = np.minimum(np.searchsorted(chunk_max, slots), len(copies) - 1)
            after = seqs > chunk_seq[at]
            slots = np.unique(slots[after])
            pos = np.searchsorted(self._slots[:n], slots)
            ok = pos < n
            ok[ok] = self._slots[pos[ok]] == slots[ok]
            slots, pos = slots[ok], pos[ok]
            if st.in_place:
                st.update(self._vecs[pos], slots)
            else:
                stale = slots
        self._struct = st
        self._set_stale(stale)
        self._built_at = n0
        self._building = None
        self._log_updates, self._log_removes = [], []
        self.builds += 1
        self.last_build = {
            "n": n0,
            "n_at_swap": n,
            "nlist": nlist,
            "train_s": t1 - t0,
            "add_s": time.perf_counter() - t1,
            "wall_s": time.perf_counter() - t0,
            "background": self.background,
            "stale_at_swap": len(stale),
        }
        self._built_cond.notify_all()

    def wait_built(self, timeout: float | None = None) -> bool:
        """Wait until no build is in flight (True), or ``timeout`` seconds passed (False)."""
        with self._lock:
            return self._built_cond.wait_for(lambda: self._building is None, timeout)

    def close(self, timeout: float | None = None) -> None:
        """Stop any build in flight and join its thread; the index stays usable (no new builds)."""
        with self._lock:
            self._closed = True
            self._abandon_build()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    # ------------------------------------------------------------------ input
    def _prepare(self, descriptors, n_expected: int | None, name: str) -> np.ndarray:
        arr = np.asarray(descriptors)
        if arr.dtype == bool or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise TypeError(f"{name} must be real numbers, got dtype {arr.dtype}")
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2 or arr.shape[1] != self.dim:
            raise ValueError(f"{name} must have shape (n, {self.dim}) or ({self.dim},), got {np.shape(descriptors)}")
        if n_expected is not None and arr.shape[0] != n_expected:
            raise ValueError(f"{name} has {arr.shape[0]} rows, expected {n_expected}")
        vec = np.array(arr, dtype=np.float32, order="C", copy=True)
        finite = np.isfinite(vec).all(axis=1)
        if not finite.all():
            raise ValueError(f"{name} row {int(np.flatnonzero(~finite)[0])} contains NaN or inf")
        # float64 accumulation without a float64 copy of the whole batch
        norms = np.sqrt(np.einsum("ij,ij->i", vec, vec, dtype=np.float64))
        if (norms == 0).any():
            raise ValueError(f"{name} row {int(np.flatnonzero(norms == 0)[0])} is a zero vector (no direction)")
        if self.normalize:
            vec /= norms[:, None].astype(np.float32)
        else:
            off = np.abs(norms - 1.0) > _NORM_TOL
            if off.any():
                r = int(np.flatnonzero(off)[0])
                raise ValueError(
                    f"{name} row {r} has L2 norm {norms[r]:.6g}, not 1 (normalize=False refuses unnormalised input)"
                )
        return vec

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

    @staticmethod
    def _as_ids(ids) -> np.ndarray:
        arr = np.atleast_1d(np.asarray(ids))
        if arr.ndim != 1:
            raise ValueError(f"ids must be 1-D, got shape {np.shape(ids)}")
        if arr.size == 0:
            return arr.astype(np.uint64)
        if not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"ids must be integers (uint64), got dtype {arr.dtype}")
        if np.issubdtype(arr.dtype, np.signedinteger) and (arr < 0).any():
            raise ValueError(f"ids must be non-negative (uint64), got {int(arr[arr < 0][0])}")
        return arr.astype(np.uint64)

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
        id_arr = self._as_ids(ids)
        n = len(id_arr)
        st = np.atleast_1d(np.asarray(stamps))
        if st.shape != (n,):
            raise ValueError(f"stamps must have shape ({n},) to match ids, got {np.shape(stamps)}")
        if not (np.issubdtype(st.dtype, np.floating) or np.issubdtype(st.dtype, np.integer)) or st.dtype == bool:
            raise TypeError(f"stamps must be float seconds, got dtype {st.dtype}")
        st = st.astype(np.float64)
        if not np.isfinite(st).all():
            raise ValueError("stamps contain NaN or inf")
        vec = self._prepare(descriptors, n, "descriptors")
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
        arr = self._as_ids(ids)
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
    def _eligible(self, exclude_recent_s, exclude_recent_n, now_stamp):
        """Entries that may be returned: ``(cut, mask)``; the eligible entries
        are ``mask`` when it is not None, else the first ``cut`` ones."""
        n = self._n
        cut, mask = n, None
        if exclude_recent_n is not None:
            if isinstance(exclude_recent_n, bool) or not isinstance(exclude_recent_n, numbers.Integral) or exclude_recent_n < 0:
                raise ValueError(f"exclude_recent_n must be a non-negative integer, got {exclude_recent_n!r}")
            cut = max(0, n - int(exclude_recent_n))
        if exclude_recent_s is not None:
            if not isinstance(exclude_recent_s, numbers.Real) or not np.isfinite(exclude_recent_s) or exclude_recent_s < 0:
                raise ValueError(f"exclude_recent_s must be a finite non-negative number, got {exclude_recent_s!r}")
            if now_stamp is None:
                now = self._stamps[n - 1]
            elif not isinstance(now_stamp, numbers.Real) or not np.isfinite(now_stamp):
                raise ValueError(f"now_stamp must be a finite number of seconds, got {now_stamp!r}")
            else:
                now = float(now_stamp)
            window = float(exclude_recent_s)
            st = self._stamps[:n]
            # Recent = stamped within exclude_recent_s before now, or after now.
            if self._stamps_sorted:
                # now - stamp falls as stamp rises, so the old entries are a
                # prefix; bisect, then settle the boundary with the same test.
                t = int(np.searchsorted(st, now - window, side="left"))
                while t > 0 and (now - st[t - 1]) <= window:
                    t -= 1
                while t < n and not ((now - st[t]) <= window):
                    t += 1
                cut = min(cut, t)
            else:
                mask = (now - st) > window
                mask[cut:] = False
        elif now_stamp is not None and not (isinstance(now_stamp, numbers.Real) and np.isfinite(now_stamp)):
            raise ValueError(f"now_stamp must be a finite number of seconds, got {now_stamp!r}")
        if mask is not None and mask[: int(mask.sum())].all():
            cut, mask = int(mask.sum()), None  # a prefix after all
        return cut, mask

    @staticmethod
    def _top(s: np.ndarray, k: int) -> np.ndarray:
        """Indices of the k largest of s, best first."""
        if k < len(s):
            part = np.argpartition(-s, k - 1)[:k]
            return part[np.argsort(-s[part], kind="stable")]
        return np.argsort(-s, kind="stable")

    def _exact_search(self, q: np.ndarray, k: int, cut: int, mask):
        if mask is None:
            s = self._vecs[:cut] @ q
            top = self._top(s, k)
            return s[top], top
        s = self._vecs[: self._n] @ q
        s[~mask] = -np.inf
        top = self._top(s, k)
        return s[top], top

    def _approx_search(self, q: np.ndarray, k: int, cut: int, mask, n_eligible: int):
        st = self._struct
        n = self._n
        slots = self._slots[:n]
        short = min(max(self.rerank, k), n_eligible)
        keep_alive = None
        if mask is None and cut == n:
            sel = None
        elif mask is None:
            sel = st.range_selector(int(slots[cut - 1]))
        else:
            if st.labels is None:
                bits = np.zeros(self._next_slot, dtype=bool)
                bits[slots[mask]] = True
            else:
                labels = st.labels.values
                at = np.minimum(np.searchsorted(slots, labels), n - 1)
                bits = (slots[at] == labels) & mask[at]
            keep_alive = np.packbits(bits, bitorder="little")
            sel = faiss.IDSelectorBitmap(len(bits), faiss.swig_ptr(keep_alive))
        if st.labels is not None:
            params = faiss.SearchParametersHNSW(efSearch=max(self.ef_search, short))
        else:
            params = faiss.SearchParametersIVF(nprobe=self.nprobe_for(st.nlist))
        if sel is not None:
            params.sel = sel
        _, found = st.index.search(q[None], short, params=params)
        del keep_alive  # the bitmap must outlive the search call above
        found = st.found_slots(found[0])
        pos = np.searchsorted(slots, found)
        ok = pos < n
        ok[ok] = slots[pos[ok]] == found[ok]  # removed entries are gone
        stale = self._stale
        if len(stale):
            at = np.minimum(np.searchsorted(stale, found), len(stale) - 1)
            ok &= stale[at] != found  # the structure holds an old vector: scored below instead
            pos = pos[ok]
            # the delta set, scored exactly from its contiguous copy (no gather per query);
            # its positions increase with its slots, so the time cut is a prefix of it
            sp = self._delta_pos
            if mask is None:
                m = int(np.searchsorted(sp, cut))
                ds, sp = self._delta_vecs[:m] @ q, sp[:m]
            else:
                eligible = mask[sp]
                ds, sp = (self._delta_vecs @ q)[eligible], sp[eligible]
            if len(pos) + len(sp) < k:
                return self._exact_search(q, k, cut, mask)
            s = np.concatenate([self._vecs[pos] @ q, ds])
            pos = np.concatenate([pos, sp])
        else:
            pos = pos[ok]
            if len(pos) < k:
                # Too few eligible entries in the probed cells / reachable graph:
                # an exact scan of the eligible entries keeps the promise of k.
                return self._exact_search(q, k, cut, mask)
            # Re-rank the shortlist with the stored float vectors: exact cosines.
            s = self._vecs[pos] @ q
        top = self._top(s, k)
        return s[top], pos[top]

    def _set_stale(self, slots: np.ndarray) -> None:
        """The delta set: sorted present slots, their positions and a contiguous copy of their
        vectors (lock held; called again by every edit that moves positions)."""
        self._stale = np.asarray(slots, dtype=np.int64)
        self._delta_pos = np.searchsorted(self._slots[: self._n], self._stale)
        self._delta_vecs = self._vecs[self._delta_pos]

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
        q = self._prepare(descriptor, 1, "descriptor")[0]
        with self._lock:
            if self._n == 0:
                return []
            cut, mask = self._eligible(exclude_recent_s, exclude_recent_n, now_stamp)
            n_eligible = cut if mask is None else int(mask.sum())
            if n_eligible == 0:
                return []
            kk = min(int(k), n_eligible)
            if self._struct is None:
                sims, pos = self._exact_search(q, kk, cut, mask)
            else:
                sims, pos = self._approx_search(q, kk, cut, mask, n_eligible)
            if min_similarity is not None:
                keep = sims >= float(min_similarity)
                sims, pos = sims[keep], pos[keep]
            return [
                Match(int(self._ids[p]), float(self._stamps[p]), float(s)) for p, s in zip(pos.tolist(), sims.tolist())
            ]

    # ---------------------------------------------------------- re-embedding
    def replace_descriptors(self, descriptors) -> None:
        """Swap every stored vector (after re-embedding with a new model).

        ``descriptors`` is (len(self), dim) in insertion order; ids and stamps
        are kept. The old vectors stay in place if validation fails. Any
        approximate index is dropped (a new model moves the descriptor
        distribution) and rebuilt; search is exact until the rebuild is in.
        """
        with self._lock:
            vec = self._prepare(descriptors, self._n, "descriptors")
            self._vecs[: self._n] = vec
            self._abandon_build()
            self._struct = None
            self._set_stale(np.empty(0, dtype=np.int64))
            self._maybe_build()

    def update_descriptors(self, ids, descriptors) -> None:
        """Replace the vectors of some entries (a re-embedded slice).

        ``ids`` must all be present; ``descriptors`` is (len(ids), dim). Nothing
        changes if a check fails. IVF kinds re-assign just these entries to
        the existing cells (quantizer not retrained); with HNSW they join the
        delta set (scored exactly) until the next rebuild.
        """
        with self._lock:
            id_arr = self._as_ids(ids)
            vec = self._prepare(descriptors, len(id_arr), "descriptors")
            if len(np.unique(id_arr)) != len(id_arr):
                raise ValueError("ids contain duplicates within this update")
            pos = self._positions(id_arr)
            if len(pos) == 0:
                return
            self._vecs[pos] = vec
            slots = self._slots[pos]
            self._update_seq += 1
            if self._building is not None:
                self._log_updates.append((slots.copy(), self._update_seq))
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
            id_arr = self._as_ids(ids)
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
            if self._building is not None:
                self._log_removes.append(gone)
            size = self.switch_size()
            if size is None or m < size:
                self._abandon_build()
                self._struct = None
                self._set_stale(np.empty(0, dtype=np.int64))
                return
            if self._struct is not None:
                self._struct.remove(gone)
                self._set_stale(np.setdiff1d(self._stale, gone, assume_unique=True))
                self._maybe_build()

    # ----------------------------------------------------------------- state
    def _config(self) -> dict:
        return {
            "dim": self.dim,
            "exact": self.exact,
            "normalize": self.normalize,
            "approx": self.approx,
            "approx_threshold": self.approx_threshold,
            "nprobe": self.nprobe,
            "rerank": self.rerank,
            "nlist": self.nlist,
            "pq_m": self.pq_m,
            "retrain_growth": self.retrain_growth,
            "hnsw_m": self.hnsw_m,
            "ef_construction": self.ef_construction,
            "ef_search": self.ef_search,
            "background": self.background,
            "rebuild_fraction": self.rebuild_fraction,
        }

    def state_dict(self) -> dict:
        """Plain dict of numpy arrays and scalars (picklable / np.savez-able).

        Taken under the lock: a save during a build is the entries as they are
        (the approximate structure is not saved; loading rebuilds it)."""
        with self._lock:
            return {
                **self._config(),
                "ids": self.ids(),
                "stamps": self.stamps(),
                "descriptors": self.descriptors(),
            }

    def load_state_dict(self, state: dict) -> None:
        """Replace the contents with ``state`` (from :meth:`state_dict`).

        Refuses (ValueError) a different ``dim``; the mode and search settings
        of THIS index are kept (any approximate index is rebuilt from the
        vectors, in one build, in the background unless ``background=False``).
        Nothing changes when the state is refused.
        """
        missing = [key for key in ("dim", "ids", "stamps", "descriptors") if key not in state]
        if missing:
            raise KeyError(f"index state lacks {missing}")
        if int(state["dim"]) != self.dim:
            raise ValueError(f"index state has dim {int(state['dim'])}, this index has dim {self.dim}")
        ids = np.asarray(state["ids"])
        descs = np.asarray(state["descriptors"])
        if descs.shape != (len(ids), self.dim):
            raise ValueError(f"index state descriptors have shape {descs.shape}, expected ({len(ids)}, {self.dim})")
        # Checked and stored by a scratch exact index, so a bad state changes
        # nothing; normalize=False: stored vectors are unit length and load
        # bit for bit (renormalising would perturb the last float bit).
        fresh = DescriptorIndex(self.dim, normalize=False)
        fresh.add(ids, descs, state["stamps"])
        with self._lock:
            self._abandon_build()
            self._reset()
            for name in ("_vecs", "_ids", "_stamps", "_slots", "_n", "_next_slot", "_ids_sorted", "_stamps_sorted"):
                setattr(self, name, getattr(fresh, name))
            self._maybe_build()
