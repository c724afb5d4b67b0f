"""Building the approximate structure, in a thread, and swapping it in.

Building the approximate structure (the switch from exact, an IVF retrain
after ``retrain_growth`` times more entries, an HNSW rebuild) runs in a
daemon thread when ``background=True`` (default), so the ``add`` that crosses
the size returns at once. The builder copies the vectors in chunks under
the index's lock and feeds faiss outside it (faiss releases the GIL); it
then catches up with the entries added meanwhile and, holding the lock for
the last few, swaps the new structure in. Until then queries use the
previous structure (or the exact scan): no query ever waits for a build. Edits
made during the build are logged and applied at the swap: removed entries
are dropped from the new structure, descriptors updated after their chunk
was copied are re-assigned (IVF) or enter the delta set (HNSW). ``close()``
stops a build; ``wait_built()`` waits for one. With ``background=False`` the
same build runs inside the calling ``add``.

The builder thread takes the index's lock only to copy a chunk and to swap.
"""

from __future__ import annotations

import contextlib
import threading
import time
import weakref

import numpy as np

from .structure import SQ_TRAIN_POINTS, TRAIN_POINTS_PER_CENTROID, Structure

# Rows copied per lock hold while building: short holds, few round trips.
_BUILD_CHUNK = 8192
# The builder swaps once at most this many entries arrived since its last
# chunk (they are added under the lock); more: another catch-up round first.
_SWAP_TAIL = 64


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


class BackgroundBuild:
    """The build part of :class:`~airloop_core.index.DescriptorIndex`: its thread and the edits
    logged while it runs, over the index's entries, under the index's lock."""

    def _init_build(self) -> None:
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

    def _reset_build_log(self) -> None:
        self._built_at = 0  # entries when the current structure's build started
        self._update_seq = 0  # counts descriptor updates (orders them against a build's copies)
        self._log_updates: list[tuple[np.ndarray, int]] = []  # during a build: (slots, seq)
        self._log_removes: list[np.ndarray] = []

    @property
    def building(self) -> bool:
        """True while a build is in flight."""
        return self._building is not None

    def _note_update(self, slots: np.ndarray) -> None:
        """The descriptors of ``slots`` changed (lock held): ordered against the copies of a build in flight."""
        self._update_seq += 1
        if self._building is not None:
            self._log_updates.append((slots.copy(), self._update_seq))

    def _note_removal(self, gone: np.ndarray) -> None:
        """The entries of ``gone`` (sorted slots) were removed (lock held)."""
        if self._building is not None:
            self._log_removes.append(gone)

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
                target=BackgroundBuild._build, args=(weakref.ref(self), self._epoch), name="descriptor-index-build",
                daemon=True,
            )
            self._thread.start()
        else:
            BackgroundBuild._build(weakref.ref(self), self._epoch)

    def _abandon_build(self) -> None:
        """Forget a build in flight (caller holds the lock); its thread stops at its next check."""
        if self._building is not None:
            self._epoch += 1
            self._building = None
            self._log_updates, self._log_removes = [], []
            self._built_cond.notify_all()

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
                    m = min(n0, nlist * TRAIN_POINTS_PER_CENTROID if nlist else SQ_TRAIN_POINTS)
                    rows = np.sort(np.random.default_rng(1234).choice(n0, m, replace=False)) if m < n0 else None
                    train = owner._vecs[:n0].copy() if rows is None else owner._vecs[rows]
            del owner
            if train is not None:
                index.train(train)
                del train
            t1 = time.perf_counter()
            st = Structure(kind, index, nlist)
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

    def _swap(self, st: Structure, copies, n0: int, nlist: int, t0: float, t1: float) -> None:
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
