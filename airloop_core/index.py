"""Descriptor index for loop-closure candidates: cosine top-k with temporal exclusion.

Vectors are L2-normalised float32 and searched by inner product, so the
similarity is the cosine ``s = <q, x> / (|q| |x|)`` in [-1, 1].

* ``exact=True``: ``faiss.IndexFlatIP`` (brute force, exact).
* ``exact=False``: ``faiss.IndexHNSWFlat`` (approximate graph search) for
  large maps; typically > 0.95 recall of the exact top-k with the defaults,
  but not guaranteed. If a filtered HNSW search returns fewer candidates than
  are eligible, the query falls back to an exact scan of the eligible entries
  so that exclusion never starves the result.

Entries are kept in insertion order; position p in faiss is the p-th added
entry, and the index's own arrays map positions to ``ids`` (uint64) and
``stamps`` (float64 s). "Most recent" means most recently added.

Temporal exclusion (to skip the trivially similar frames just before the
query) is applied as a faiss ID selector, so faiss returns the best k among
the ELIGIBLE entries: no over-fetching, no starvation.

Input descriptors are normalised by default (``normalize=True``; the
reference network's descriptors are not unit length and every comparison is
a cosine). With ``normalize=False`` vectors whose norm differs from 1 by more
than ``1e-3`` are refused. Zero, NaN or inf vectors are always refused.
"""

from __future__ import annotations

import numbers
from typing import NamedTuple

import faiss
import numpy as np

_NORM_TOL = 1e-3


class Match(NamedTuple):
    """One query result."""

    id: int
    stamp: float
    similarity: float


class DescriptorIndex:
    """Cosine nearest-neighbour index over (id, stamp, descriptor) entries."""

    def __init__(
        self,
        dim: int,
        exact: bool = True,
        *,
        normalize: bool = True,
        hnsw_m: int = 32,
        ef_construction: int = 40,
        ef_search: int = 64,
    ):
        if isinstance(dim, bool) or not isinstance(dim, numbers.Integral) or dim < 1:
            raise ValueError(f"dim must be a positive integer, got {dim!r}")
        for name, value in (("hnsw_m", hnsw_m), ("ef_construction", ef_construction), ("ef_search", ef_search)):
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        self.dim = int(dim)
        self.exact = bool(exact)
        self.normalize = bool(normalize)
        self.hnsw_m = int(hnsw_m)
        self.ef_construction = int(ef_construction)
        self.ef_search = int(ef_search)
        self._index = self._new_faiss_index()
        # Capacity-doubling buffers: one-at-a-time adds stay O(1) amortised.
        self._ids = np.empty(0, dtype=np.uint64)
        self._stamps = np.empty(0, dtype=np.float64)
        self._n = 0

    # ------------------------------------------------------------------ build
    def _new_faiss_index(self):
        if self.exact:
            return faiss.IndexFlatIP(self.dim)
        index = faiss.IndexHNSWFlat(self.dim, self.hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = self.ef_construction
        index.hnsw.efSearch = self.ef_search
        return index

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
            cap = max(need, 2 * len(self._ids), 16)
            ids = np.empty(cap, dtype=np.uint64)
            stamps = np.empty(cap, dtype=np.float64)
            ids[: self._n] = self._ids[: self._n]
            stamps[: self._n] = self._stamps[: self._n]
            self._ids, self._stamps = ids, stamps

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
        scalars and a (dim,) vector. Nothing is added if any check fails."""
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
        if self._n:
            old = self._ids[: self._n]
            # Fast path for the usual increasing frame ids; full check otherwise.
            if id_arr.min() <= old.max():
                dup = np.isin(id_arr, old)
                if dup.any():
                    raise ValueError(f"id {int(id_arr[dup][0])} is already in the index")
        self._grow(n)
        self._index.add(vec)
        self._ids[self._n : self._n + n] = id_arr
        self._stamps[self._n : self._n + n] = st
        self._n += n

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
        if self._n == 0:
            return np.empty((0, self.dim), dtype=np.float32)
        return self._index.reconstruct_n(0, self._n)

    # ----------------------------------------------------------------- query
    def _eligible(self, exclude_recent_s, exclude_recent_n, now_stamp) -> np.ndarray | None:
        """Mask of entries that may be returned; None when nothing is excluded."""
        n = self._n
        mask = None
        if exclude_recent_n is not None:
            if isinstance(exclude_recent_n, bool) or not isinstance(exclude_recent_n, numbers.Integral) or exclude_recent_n < 0:
                raise ValueError(f"exclude_recent_n must be a non-negative integer, got {exclude_recent_n!r}")
            if exclude_recent_n > 0:
                mask = np.ones(n, dtype=bool)
                mask[max(0, n - int(exclude_recent_n)) :] = False
        if exclude_recent_s is not None:
            if not isinstance(exclude_recent_s, numbers.Real) or not np.isfinite(exclude_recent_s) or exclude_recent_s < 0:
                raise ValueError(f"exclude_recent_s must be a finite non-negative number, got {exclude_recent_s!r}")
            if now_stamp is None:
                now = self._stamps[n - 1]
            elif not isinstance(now_stamp, numbers.Real) or not np.isfinite(now_stamp):
                raise ValueError(f"now_stamp must be a finite number of seconds, got {now_stamp!r}")
            else:
                now = float(now_stamp)
            # Recent = stamped within exclude_recent_s before now, or after now.
            recent = (now - self._stamps[:n]) <= float(exclude_recent_s)
            mask = ~recent if mask is None else (mask & ~recent)
        elif now_stamp is not None and not (isinstance(now_stamp, numbers.Real) and np.isfinite(now_stamp)):
            raise ValueError(f"now_stamp must be a finite number of seconds, got {now_stamp!r}")
        return mask

    def _search(self, q: np.ndarray, k: int, eligible: np.ndarray | None, n_eligible: int):
        params_cls = faiss.SearchParameters if self.exact else faiss.SearchParametersHNSW
        keep_alive = None
        if eligible is None:
            params = None if self.exact else faiss.SearchParametersHNSW(efSearch=max(self.ef_search, k))
        else:
            cut = n_eligible
            if eligible[:cut].all():
                # Eligible entries are a prefix (increasing stamps and/or count
                # exclusion): a range selector needs no bitmap.
                sel = faiss.IDSelectorRange(0, cut)
            else:
                keep_alive = np.packbits(eligible, bitorder="little")
                sel = faiss.IDSelectorBitmap(self._n, faiss.swig_ptr(keep_alive))
            params = params_cls(sel=sel)
            if not self.exact:
                params.efSearch = max(self.ef_search, k)
        sims, pos = self._index.search(q, k) if params is None else self._index.search(q, k, params=params)
        del keep_alive  # the bitmap must outlive the search call above
        sims, pos = sims[0], pos[0]
        valid = pos >= 0
        sims, pos = sims[valid], pos[valid]
        if not self.exact and len(pos) < min(k, n_eligible):
            # Filtered graph search can dead-end; an exact scan of the
            # eligible entries keeps the promise of k results.
            cand = np.flatnonzero(eligible) if eligible is not None else np.arange(self._n)
            vec = self._index.reconstruct_batch(cand.astype(np.int64))
            s = vec @ q[0]
            top = np.argsort(-s, kind="stable")[:k]
            sims, pos = s[top], cand[top]
        return sims, pos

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
        among the remaining entries are returned; those below
        ``min_similarity`` (cosine) are dropped.
        """
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        if min_similarity is not None and (not isinstance(min_similarity, numbers.Real) or np.isnan(min_similarity)):
            raise ValueError(f"min_similarity must be a number, got {min_similarity!r}")
        q = self._prepare(descriptor, 1, "descriptor")
        if self._n == 0:
            return []
        eligible = self._eligible(exclude_recent_s, exclude_recent_n, now_stamp)
        n_eligible = self._n if eligible is None else int(eligible.sum())
        if n_eligible == 0:
            return []
        sims, pos = self._search(q, min(int(k), n_eligible), eligible, n_eligible)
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
        are kept. The old vectors stay in place if validation fails.
        """
        vec = self._prepare(descriptors, self._n, "descriptors")
        index = self._new_faiss_index()
        if len(vec):
            index.add(vec)
        self._index = index

    # ----------------------------------------------------------------- state
    def _config(self) -> dict:
        return {
            "dim": self.dim,
            "exact": self.exact,
            "normalize": self.normalize,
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

        Refuses (ValueError) a different ``dim``; ``exact`` and the HNSW
        settings of THIS index are kept (the graph is rebuilt from vectors).
        """
        missing = [key for key in ("dim", "ids", "stamps", "descriptors") if key not in state]
        if missing:
            raise KeyError(f"index state lacks {missing}")
        if int(state["dim"]) != self.dim:
            raise ValueError(f"index state has dim {int(state['dim'])}, this index has dim {self.dim}")
        # normalize=False: stored vectors are already unit length and are
        # loaded bit for bit (renormalising would perturb the last float bit).
        fresh = DescriptorIndex(
            self.dim,
            self.exact,
            normalize=False,
            hnsw_m=self.hnsw_m,
            ef_construction=self.ef_construction,
            ef_search=self.ef_search,
        )
        ids = np.asarray(state["ids"])
        descs = np.asarray(state["descriptors"])
        if descs.shape != (len(ids), self.dim):
            raise ValueError(f"index state descriptors have shape {descs.shape}, expected ({len(ids)}, {self.dim})")
        fresh.add(ids, descs, state["stamps"])
        self._index, self._ids, self._stamps, self._n = fresh._index, fresh._ids, fresh._stamps, fresh._n
