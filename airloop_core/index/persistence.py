"""Saving and loading a :class:`~airloop_core.index.DescriptorIndex`: its settings and entries.

The approximate structure is never saved; loading rebuilds it from the vectors.
"""

from __future__ import annotations

import numpy as np


class IndexState:
    """``state_dict`` / ``load_state_dict`` of :class:`~airloop_core.index.DescriptorIndex`."""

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
        fresh = type(self)(self.dim, normalize=False)
        fresh.add(ids, descs, state["stamps"])
        with self._lock:
            self._abandon_build()
            self._reset()
            for name in ("_vecs", "_ids", "_stamps", "_slots", "_n", "_next_slot", "_ids_sorted", "_stamps_sorted"):
                setattr(self, name, getattr(fresh, name))
            self._maybe_build()
