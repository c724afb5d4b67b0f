"""Descriptor index for loop-closure candidates: cosine top-k with temporal exclusion.

Vectors are L2-normalised float32 and compared by inner product, so the
similarity is the cosine ``s = <q, x> / (|q| |x|)`` in [-1, 1].

Storage and modes
-----------------
The normalised float vectors are kept once, in insertion order, in the index
(they are needed anyway: for saving, for re-embedding, for rebuilding an
approximate index and for the exact re-rank below). Search runs in one of
two modes:

* exact: a brute-force scan of the stored vectors (:mod:`.exact`).
* approximate: a faiss index over the same vectors proposes a shortlist of
  ``rerank`` candidates, which are then re-scored with the stored float
  vectors, so every returned similarity is the exact cosine and the order of
  the returned entries is exact; only membership of the top-k is approximate
  (:mod:`.approximate`, over a :mod:`.structure`).

``exact`` chooses between them: ``True`` (default, backward compatible):
always exact. ``False``: approximate as soon as the approximate index can be
built. ``None`` ("auto"): exact while the index holds fewer than
``approx_threshold`` entries, approximate from there on.

The parts
---------
* :mod:`.descriptor_index`: :class:`DescriptorIndex` (settings, entries, edits, query) and :class:`Match`.
* :mod:`.checks`: what callers hand in (ids, descriptors and their normalisation, positive integers).
* :mod:`.exclusion`: which entries a query may return (temporal exclusion).
* :mod:`.exact`: the exact scan.
* :mod:`.structure`: the approximate kinds and one built faiss structure.
* :mod:`.approximate`: search through that structure: shortlist, delta set, exact re-rank.
* :mod:`.background_build`: building a structure in a thread and swapping it in.
* :mod:`.persistence`: :meth:`DescriptorIndex.state_dict` and :meth:`DescriptorIndex.load_state_dict`.
"""

from .descriptor_index import DescriptorIndex, Match
from .structure import APPEND_ONLY_KINDS, APPROX_KINDS, GRAPH_KINDS

__all__ = ["APPEND_ONLY_KINDS", "APPROX_KINDS", "GRAPH_KINDS", "DescriptorIndex", "Match"]
