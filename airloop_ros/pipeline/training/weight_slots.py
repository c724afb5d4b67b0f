"""Weights from the learner process to the node: two float32 slots in one anonymous shared buffer.

The child copies the model's floating-point tensors into a free slot and marks it busy
(:func:`write_weights`); the node copies them into its own model and hands the slot back
(:func:`read_weights`), so a slot is never overwritten while it is read and weights never travel
through the pipe. A memfd has no name in the file system: a crash of either process leaves nothing
behind, and each child maps the same buffer through the descriptor it inherits.
"""

from __future__ import annotations

import mmap
import os

import numpy as np
import torch

__all__ = ["SharedSlots", "layout_size", "read_weights", "weight_layout", "write_weights"]

_HEADER = 64   # bytes before the slots in the shared buffer: the two slots' busy flags (int32)


class SharedSlots:
    """Two float32 weight slots and their busy flags (``busy``, int32) in one memfd; ``fd`` given: map
    the buffer a parent made (the child)."""

    def __init__(self, n_floats: int, fd: int | None = None):
        size = _HEADER + 2 * 4 * max(1, n_floats)
        if fd is None:
            fd = os.memfd_create("airloop-learner-weights", os.MFD_CLOEXEC)
            os.ftruncate(fd, size)
        self.fd = fd
        self._map = mmap.mmap(fd, size)
        self.busy = torch.from_numpy(np.frombuffer(self._map, dtype=np.int32, count=2))
        self.slots = torch.from_numpy(np.frombuffer(self._map, dtype=np.float32, count=2 * max(1, n_floats),
                                                    offset=_HEADER).reshape(2, -1))


def weight_layout(model: torch.nn.Module) -> list[tuple[str, tuple, int]]:
    """(name, shape, offset) of the model's floating-point tensors in one flat float32 buffer."""
    out, off = [], 0
    for name, t in model.state_dict().items():
        if t.is_floating_point():
            out.append((name, tuple(t.shape), off))
            off += t.numel()
    return out


def layout_size(layout) -> int:
    if not layout:
        return 0
    name, shape, off = layout[-1]
    return off + int(np.prod(shape, dtype=np.int64))


def write_weights(model: torch.nn.Module, layout, slot: torch.Tensor) -> None:
    sd = model.state_dict()
    with torch.no_grad():
        for name, shape, off in layout:
            t = sd[name]
            slot[off:off + t.numel()].copy_(t.detach().reshape(-1))


def read_weights(model: torch.nn.Module, layout, slot: torch.Tensor) -> None:
    sd = model.state_dict()
    with torch.no_grad():
        for name, shape, off in layout:
            t = sd[name]
            t.copy_(slot[off:off + t.numel()].view(shape))
