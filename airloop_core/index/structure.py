"""The approximate kinds and one built faiss structure over entries named by slot.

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

Each entry has a "slot" (its faiss id), increasing with position and never
reused, so a structure built earlier still names entries after removals.
"""

from __future__ import annotations

import faiss
import numpy as np

APPROX_KINDS = ("ivf_fastscan", "hnsw_sq", "hnsw", "ivf_pq", "ivf_flat")
GRAPH_KINDS = ("hnsw_sq", "hnsw")  # faiss HNSW: no deletion, the delta set instead
# Kinds never edited in place: the delta set and filtered removals instead. faiss's HNSW
# cannot delete; its IVF fast-scan deletes, but entries added to a list after a deletion
# are then often not found again (faiss 1.16.1; test_index_approx pins it), so it is only
# ever appended to.
APPEND_ONLY_KINDS = GRAPH_KINDS + ("ivf_fastscan",)
# faiss warns below 39 training points per centroid: the k-means is poorly fed.
POINTS_PER_CENTROID = 39
MIN_NLIST = 16
MAX_NLIST = 4096
PQ_BITS = 8
# IVF fast-scan: 4-bit PQ codes (16 centroids per sub-vector), scanned with SIMD lookup tables.
FASTSCAN_BITS = 4
# IVF fast-scan probes this fraction of its cells by default: its scan is cheap enough that
# recall, not time, decides, and the fraction (not a count) keeps recall as the map grows.
FASTSCAN_PROBE_FRACTION = 4
DEFAULT_NPROBE = 32
# Stale + removed share that starts a rebuild of an append-only kind: fast-scan rebuilds in
# seconds, so its delta set is kept small; a graph rebuild costs minutes.
DEFAULT_REBUILD_FRACTION = {"ivf_fastscan": 0.01, "hnsw_sq": 0.05, "hnsw": 0.05}
# k-means on a sample of this many points per centroid: bounded train time.
TRAIN_POINTS_PER_CENTROID = 64
# HNSW-SQ: the 8-bit scalar quantiser's per-dimension ranges from this many vectors.
SQ_TRAIN_POINTS = 65536


def default_pq_m(dim: int) -> int:
    """Sub-vectors of about 8 dimensions: the largest divisor of dim <= dim / 8."""
    top = max(1, dim // 8)
    return max(m for m in range(1, top + 1) if dim % m == 0)


def fastscan_m(dim: int) -> int:
    """Sub-vectors of about 4 dimensions (4-bit codes: as many bytes as an 8-bit PQ of dim / 8)."""
    top = max(1, dim // 4)
    return max(m for m in range(1, top + 1) if dim % m == 0)


class Growing:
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


class Structure:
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
        self.labels = Growing() if kind in GRAPH_KINDS else None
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
