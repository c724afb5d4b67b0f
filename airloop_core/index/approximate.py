"""Approximate search through a :class:`~airloop_core.index.structure.Structure`.

A faiss structure over the stored vectors proposes a shortlist of ``rerank``
candidates, re-scored with the stored float vectors: every returned
similarity is the exact cosine and the order is exact; only membership of the
top-k is approximate. When the structure finds fewer eligible entries than
asked for (a small or scattered eligible set), the query falls back to an
exact scan of the eligible entries, so exclusion never starves the result.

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
"""

from __future__ import annotations

import math

import faiss
import numpy as np

from .exact import exact_search, top
from .structure import (
    DEFAULT_NPROBE,
    FASTSCAN_BITS,
    FASTSCAN_PROBE_FRACTION,
    GRAPH_KINDS,
    MAX_NLIST,
    MIN_NLIST,
    PQ_BITS,
    POINTS_PER_CENTROID,
    TRAIN_POINTS_PER_CENTROID,
    Structure,
    fastscan_m,
)


class ApproximateSearch:
    """The approximate part of :class:`~airloop_core.index.DescriptorIndex`: its structure
    (``_struct``, None in exact mode) and delta set, over the index's entries, under the index's lock."""

    def _reset_structure(self) -> None:
        self._struct: Structure | None = None  # None: exact mode
        self._stale = np.empty(0, dtype=np.int64)  # sorted slots scored exactly (the delta set)
        self._delta_vecs = np.empty((0, self.dim), dtype=np.float32)  # their vectors, same order
        self._delta_pos = np.empty(0, dtype=np.int64)  # their positions, same order

    def _drop_structure(self) -> None:
        """Back to exact search (lock held)."""
        self._struct = None
        self._set_stale(np.empty(0, dtype=np.int64))

    @property
    def mode(self) -> str:
        """The search now in use: ``"exact"`` or the approximate kind."""
        return "exact" if self._struct is None else self.approx

    @property
    def _approx(self):
        """The faiss index in use (None in exact mode)."""
        return None if self._struct is None else self._struct.index

    @property
    def delta_size(self) -> int:
        """Entries scored exactly beside the approximate structure (HNSW's stale entries)."""
        return len(self._stale) if self._struct is not None else 0

    def min_train_size(self) -> int:
        """Fewest entries the approximate kind can be built from."""
        if self.approx in GRAPH_KINDS:
            return 1
        need = POINTS_PER_CENTROID * (self.nlist or MIN_NLIST)
        if self.approx == "ivf_pq":
            need = max(need, POINTS_PER_CENTROID * (1 << PQ_BITS))
        elif self.approx == "ivf_fastscan":
            need = max(need, POINTS_PER_CENTROID * (1 << FASTSCAN_BITS))
        return need

    def nprobe_for(self, nlist: int) -> int:
        """IVF cells probed per query with ``nlist`` cells: ``nprobe`` when set, else the
        kind's default (a quarter of the cells for fast-scan, 32 for the others)."""
        if self.nprobe is not None:
            want = self.nprobe
        elif self.approx == "ivf_fastscan":
            want = -(-nlist // FASTSCAN_PROBE_FRACTION)
        else:
            want = DEFAULT_NPROBE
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
        fed = 2 ** int(math.log2(max(n // POINTS_PER_CENTROID, 1)))
        return int(max(MIN_NLIST, min(target, fed, MAX_NLIST)))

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
            index = faiss.IndexIVFPQFastScan(quantizer, self.dim, nlist, fastscan_m(self.dim), FASTSCAN_BITS,
                                             faiss.METRIC_L2)
        else:
            index = faiss.IndexIVFPQ(quantizer, self.dim, nlist, self.pq_m, PQ_BITS, faiss.METRIC_L2)
        index.cp.max_points_per_centroid = TRAIN_POINTS_PER_CENTROID
        return index, nlist

    def _set_stale(self, slots: np.ndarray) -> None:
        """The delta set: sorted present slots, their positions and a contiguous copy of their
        vectors (lock held; called again by every edit that moves positions)."""
        self._stale = np.asarray(slots, dtype=np.int64)
        self._delta_pos = np.searchsorted(self._slots[: self._n], self._stale)
        self._delta_vecs = self._vecs[self._delta_pos]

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
                return exact_search(self._vecs[:n], q, k, cut, mask)
            s = np.concatenate([self._vecs[pos] @ q, ds])
            pos = np.concatenate([pos, sp])
        else:
            pos = pos[ok]
            if len(pos) < k:
                # Too few eligible entries in the probed cells / reachable graph:
                # an exact scan of the eligible entries keeps the promise of k.
                return exact_search(self._vecs[:n], q, k, cut, mask)
            # Re-rank the shortlist with the stored float vectors: exact cosines.
            s = self._vecs[pos] @ q
        t = top(s, k)
        return s[t], pos[t]
