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
``approx_threshold`` entries, approximate from there on. The switch is a
rebuild from the stored vectors, so no entry is lost or duplicated.

Which approximate index (``approx``)
-------------------------------------
``"ivf_pq"`` (default), ``"ivf_flat"`` and ``"hnsw"`` are available;
``bench/bench_index.py`` measures them side by side (results in
``docs/results/index/``). IVF-PQ is the default because, with the float
vectors already held here for the re-rank, it adds only a few bytes of code
per keyframe, where IVF-Flat and HNSW keep a second float copy (plus a graph
for HNSW); its build is k-means on a sample plus a cheap assignment, where
single-threaded HNSW insertion is slow at a million entries; a filtered IVF
search scans the probed cells and skips excluded ids, with no graph to
dead-end in; and IVF supports removal and re-assignment of a re-embedded
slice, which a faiss HNSW graph does not (a rebuild). The coarse PQ scores
are never returned: the exact re-rank replaces them. The cost of IVF is
recall: on descriptors with little large-scale structure the true neighbours
spread over many cells and ``nprobe`` must grow with the map to hold the
top-k; HNSW holds recall better per query but costs memory and a slow
build. See the bench results before raising the map size.

Training an IVF quantizer needs enough vectors: ``39 * nlist`` (faiss's own
minimum for a well-trained k-means), with ``nlist >= 16``, and for PQ
``39 * 256`` (one 8-bit codebook per sub-vector). Below that size the index
stays exact whatever ``exact`` says (``mode`` tells which one is active) and
switches when enough entries have arrived. The cell count follows the size
(about ``sqrt(n)``, a power of two, at most 4096); the quantizer is retrained
(a full rebuild) when the index has grown ``retrain_growth`` times since the
last build, so cells stay about the same size. A rebuild happens inside the
``add`` call that crosses the size and takes the build time the bench reports.

Approximate search uses the L2 metric internally: for unit vectors
``|q - x|^2 = 2 - 2 cos``, so the ranking is the cosine ranking, and L2 is
what IVF k-means and PQ residual coding are designed for.

Entries and exclusion
---------------------
Entries are kept in insertion order ("most recent" means most recently
added); ``ids`` (uint64) and ``stamps`` (float64 s) are parallel arrays.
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
"""

from __future__ import annotations

import math
import numbers
import time
from typing import NamedTuple

import faiss
import numpy as np

_NORM_TOL = 1e-3
APPROX_KINDS = ("ivf_pq", "ivf_flat", "hnsw")
# faiss warns below 39 training points per centroid: the k-means is poorly fed.
_POINTS_PER_CENTROID = 39
_MIN_NLIST = 16
_MAX_NLIST = 4096
_PQ_BITS = 8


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


class DescriptorIndex:
    """Cosine nearest-neighbour index over (id, stamp, descriptor) entries."""

    def __init__(
        self,
        dim: int,
        exact: bool | None = True,
        *,
        normalize: bool = True,
        approx: str = "ivf_pq",
        approx_threshold: int = 16384,
        nprobe: int = 32,
        rerank: int = 100,
        nlist: int | None = None,
        pq_m: int | None = None,
        retrain_growth: float | None = 4.0,
        hnsw_m: int = 32,
        ef_construction: int = 40,
        ef_search: int = 64,
    ):
        self.dim = _positive_int("dim", dim)
        if exact is not None and not isinstance(exact, (bool, np.bool_, numbers.Integral)):
            raise ValueError(f"exact must be True, False or None (auto), got {exact!r}")
        self.exact = None if exact is None else bool(exact)
        if approx not in APPROX_KINDS:
            raise ValueError(f"approx must be one of {APPROX_KINDS}, got {approx!r}")
        self.approx = approx
        self.approx_threshold = _positive_int("approx_threshold", approx_threshold)
        self.nprobe = _positive_int("nprobe", nprobe)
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
        self.normalize = bool(normalize)
        # Capacity-growing buffers: one-at-a-time adds stay O(1) amortised.
        self._vecs = np.empty((0, self.dim), dtype=np.float32)
        self._ids = np.empty(0, dtype=np.uint64)
        self._stamps = np.empty(0, dtype=np.float64)
        # faiss id ("slot") of each entry: increasing with position, equal to
        # the position right after a build, with gaps after a remove.
        self._slots = np.empty(0, dtype=np.int64)
        self._n = 0
        self._next_slot = 0
        self._slots_are_positions = True
        self._ids_sorted = True  # strictly increasing: id lookups by bisection
        self._stamps_sorted = True  # non-decreasing: time exclusion is a prefix
        self._approx = None  # faiss index over self._vecs[:n], or None (exact mode)
        self._built_at = 0  # entries at the last build of self._approx
        # {"n", "nlist", "train_s", "add_s"} of the last build (rebuilds stall
        # the add that triggers them: worth logging), or None.
        self.last_build: dict | None = None

    # ------------------------------------------------------------ properties
    @property
    def mode(self) -> str:
        """The search now in use: ``"exact"`` or the approximate kind."""
        return "exact" if self._approx is None else self.approx

    def min_train_size(self) -> int:
        """Fewest entries the approximate kind can be built from."""
        if self.approx == "hnsw":
            return 1
        need = _POINTS_PER_CENTROID * (self.nlist or _MIN_NLIST)
        if self.approx == "ivf_pq":
            need = max(need, _POINTS_PER_CENTROID * (1 << _PQ_BITS))
        return need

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
    def _build_approx(self) -> None:
        """(Re)build the approximate index from the stored vectors, or drop it
        when there are too few of them."""
        n = self._n
        self._slots[:n] = np.arange(n, dtype=np.int64)
        self._next_slot = n
        self._slots_are_positions = True
        size = self.switch_size()
        if size is None or n < size:
            self._approx = None
            return
        x = self._vecs[:n]
        t0 = time.perf_counter()
        if self.approx == "hnsw":
            nlist = 0
            index = faiss.IndexHNSWFlat(self.dim, self.hnsw_m, faiss.METRIC_L2)
            index.hnsw.efConstruction = self.ef_construction
            index.hnsw.efSearch = self.ef_search
            t1 = t0
            index.add(x)
        else:
            nlist = self._nlist_for(n)
            quantizer = faiss.IndexFlatL2(self.dim)
            if self.approx == "ivf_flat":
                index = faiss.IndexIVFFlat(quantizer, self.dim, nlist, faiss.METRIC_L2)
            else:
                index = faiss.IndexIVFPQ(quantizer, self.dim, nlist, self.pq_m, _PQ_BITS, faiss.METRIC_L2)
            # k-means on a sample: enough per centroid, bounded build time.
            index.cp.max_points_per_centroid = 64
            index.train(x)
            t1 = time.perf_counter()
            index.add_with_ids(x, self._slots[:n])
        self._approx = index
        self._built_at = n
        self.last_build = {"n": n, "nlist": nlist, "train_s": t1 - t0, "add_s": time.perf_counter() - t1}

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
        ``retrain_growth`` times past the last build) also builds the
        approximate index from all stored vectors."""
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
        size = self.switch_size()
        if self._approx is None:
            if size is not None and self._n >= size:
                self._build_approx()
        elif self._retrain_due():
            self._build_approx()
        elif self.approx == "hnsw":
            self._approx.add(vec)
        else:
            self._approx.add_with_ids(vec, self._slots[a:b])

    def _retrain_due(self) -> bool:
        # Only IVF with an automatic cell count: more entries, more cells.
        return (
            self.approx != "hnsw"
            and self.nlist is None
            and self.retrain_growth is not None
            and self._n >= self.retrain_growth * self._built_at
        )

    # ------------------------------------------------------------------ read
    def __len__(self) -> int:
        return self._n

    def ids(self) -> np.ndarray:
        """Copy of the ids in insertion order (uint64)."""
        return self._ids[: self._n].copy()

    def stamps(self) -> np.ndarray:
        """Copy of the stamps in insertion order (float64)."""
        return self._stamps[: self._n].copy()

    def descriptors(self) -> np.ndarray:
        """Copy of the stored (normalised) vectors, (n, dim) float32, insertion order."""
        return self._vecs[: self._n].copy()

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
        n = self._n
        short = min(max(self.rerank, k), n_eligible)
        keep_alive = None
        if mask is None and cut == n:
            sel = None
        elif mask is None:
            # faiss ids at or above the first excluded entry's slot are excluded
            sel = faiss.IDSelectorRange(0, int(self._slots[cut - 1]) + 1)
        else:
            bits = np.zeros(self._next_slot, dtype=bool)
            bits[self._slots[:n][mask]] = True
            keep_alive = np.packbits(bits, bitorder="little")
            sel = faiss.IDSelectorBitmap(self._next_slot, faiss.swig_ptr(keep_alive))
        if self.approx == "hnsw":
            params = faiss.SearchParametersHNSW(efSearch=max(self.ef_search, short))
        else:
            params = faiss.SearchParametersIVF(nprobe=min(self.nprobe, self._approx.nlist))
        if sel is not None:
            params.sel = sel
        _, found = self._approx.search(q[None], short, params=params)
        del keep_alive  # the bitmap must outlive the search call above
        found = found[0]
        found = found[found >= 0]
        if len(found) < k:
            # Too few eligible entries in the probed cells / reachable graph:
            # an exact scan of the eligible entries keeps the promise of k.
            return self._exact_search(q, k, cut, mask)
        pos = found if self._slots_are_positions else np.searchsorted(self._slots[:n], found)
        # Re-rank the shortlist with the stored float vectors: exact cosines.
        s = self._vecs[pos] @ q
        top = self._top(s, k)
        return s[top], pos[top]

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
        best of the shortlist, with exact similarities); those below
        ``min_similarity`` (cosine) are dropped.
        """
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        if min_similarity is not None and (not isinstance(min_similarity, numbers.Real) or np.isnan(min_similarity)):
            raise ValueError(f"min_similarity must be a number, got {min_similarity!r}")
        q = self._prepare(descriptor, 1, "descriptor")[0]
        if self._n == 0:
            return []
        cut, mask = self._eligible(exclude_recent_s, exclude_recent_n, now_stamp)
        n_eligible = cut if mask is None else int(mask.sum())
        if n_eligible == 0:
            return []
        kk = min(int(k), n_eligible)
        if self._approx is None:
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
        are kept. The old vectors stay in place if validation fails. An
        approximate index is rebuilt (retrained: a new model moves the
        descriptor distribution).
        """
        vec = self._prepare(descriptors, self._n, "descriptors")
        self._vecs[: self._n] = vec
        self._build_approx()

    def update_descriptors(self, ids, descriptors) -> None:
        """Replace the vectors of some entries (a re-embedded slice).

        ``ids`` must all be present; ``descriptors`` is (len(ids), dim). Nothing
        changes if a check fails. IVF kinds re-assign just these entries to
        the existing cells (quantizer not retrained); HNSW is rebuilt (faiss
        graphs cannot delete).
        """
        id_arr = self._as_ids(ids)
        vec = self._prepare(descriptors, len(id_arr), "descriptors")
        if len(np.unique(id_arr)) != len(id_arr):
            raise ValueError("ids contain duplicates within this update")
        pos = self._positions(id_arr)
        if len(pos) == 0:
            return
        self._vecs[pos] = vec
        if self._approx is None:
            return
        if self.approx == "hnsw":
            self._build_approx()
            return
        slots = self._slots[pos]
        self._approx.remove_ids(np.ascontiguousarray(slots, dtype=np.int64))
        self._approx.add_with_ids(vec, slots)

    def remove(self, ids) -> None:
        """Delete entries by id (all must be present; nothing changes if one is
        not). The rest keep their order. IVF kinds delete in place; HNSW is
        rebuilt; an approximate index that falls below its training size is
        dropped (exact search)."""
        id_arr = self._as_ids(ids)
        if len(np.unique(id_arr)) != len(id_arr):
            raise ValueError("ids contain duplicates within this remove")
        pos = self._positions(id_arr)
        if len(pos) == 0:
            return
        n = self._n
        keep = np.ones(n, dtype=bool)
        keep[pos] = False
        gone_slots = self._slots[pos].copy()
        m = int(keep.sum())
        self._vecs[:m] = self._vecs[:n][keep]
        self._ids[:m] = self._ids[:n][keep]
        self._stamps[:m] = self._stamps[:n][keep]
        self._slots[:m] = self._slots[:n][keep]
        self._n = m
        if self._approx is None:
            self._slots[:m] = np.arange(m, dtype=np.int64)
            self._next_slot = m
            return
        size = self.switch_size()
        if self.approx == "hnsw" or m < size:
            self._build_approx()
            return
        self._approx.remove_ids(np.ascontiguousarray(gone_slots, dtype=np.int64))
        self._slots_are_positions = False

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
        }

    def state_dict(self) -> dict:
        """Plain dict of numpy arrays and scalars (picklable / np.savez-able)."""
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
        vectors, in one build).
        """
        missing = [key for key in ("dim", "ids", "stamps", "descriptors") if key not in state]
        if missing:
            raise KeyError(f"index state lacks {missing}")
        if int(state["dim"]) != self.dim:
            raise ValueError(f"index state has dim {int(state['dim'])}, this index has dim {self.dim}")
        config = self._config()
        config.pop("dim")
        # normalize=False: stored vectors are already unit length and are
        # loaded bit for bit (renormalising would perturb the last float bit).
        config["normalize"] = False
        fresh = DescriptorIndex(self.dim, **config)
        ids = np.asarray(state["ids"])
        descs = np.asarray(state["descriptors"])
        if descs.shape != (len(ids), self.dim):
            raise ValueError(f"index state descriptors have shape {descs.shape}, expected ({len(ids)}, {self.dim})")
        fresh.add(ids, descs, state["stamps"])
        fresh.normalize = self.normalize
        self.__dict__.update(fresh.__dict__)
