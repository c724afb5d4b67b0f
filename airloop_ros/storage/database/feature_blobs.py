"""Verification features as one blob of the keyframe store, and back.

Old stores' blobs (a fixed layout, before the named arrays) still read.
"""

from __future__ import annotations

import struct

import numpy as np

from airloop_core.verification import LocalFeatures
from airloop_core.verification.features import KINDS as FEATURE_KINDS

# Verification features as one blob: LocalFeatures.to_arrays() as named arrays, so an array the features
# gain later is kept without a change here. Blob: _FEAT_MAGIC | u16 count | per array: u8 name length,
# name, u8 dtype length, dtype (numpy's str, e.g. '<f4'), u8 ndim, ndim x u64 shape, the bytes (C order).
# Stores written before it hold the fixed layout of _FEAT_HEAD (no magic; its first byte is a kind index).
_FEAT_MAGIC = b"LFA2"
_FEAT_DTYPE_KINDS = "biufU"  # booleans, integers, floats, text (the kind): never objects
_FEAT_HEAD = struct.Struct("<BBBxIII3f")  # old blobs: kind, has_depth, has_colour, n, height, width, white


def pack_features(f: LocalFeatures) -> bytes:
    """``f`` as bytes for the store (:func:`unpack_features` restores it bit for bit, every array of it)."""
    arrays = f.to_arrays()
    parts = [_FEAT_MAGIC, struct.pack("<H", len(arrays))]
    for name, value in arrays.items():
        arr = np.asarray(value, order="C")  # (ascontiguousarray would make the 0-d kind 1-d)
        if arr.dtype.kind not in _FEAT_DTYPE_KINDS:
            raise TypeError(f"features array {name!r} has dtype {arr.dtype}; the store keeps {_FEAT_DTYPE_KINDS!r}")
        nm, dt = name.encode(), arr.dtype.str.encode()
        parts += [struct.pack("<B", len(nm)), nm, struct.pack("<B", len(dt)), dt,
                  struct.pack(f"<B{arr.ndim}Q", arr.ndim, *arr.shape), arr.tobytes()]
    return b"".join(parts)


def unpack_features(data: bytes) -> LocalFeatures:
    """The :class:`LocalFeatures` of :func:`pack_features` output (or of the older fixed layout);
    ValueError when it does not add up."""
    if data[:len(_FEAT_MAGIC)] != _FEAT_MAGIC:
        return _unpack_fixed_features(data)
    arrays, off = {}, len(_FEAT_MAGIC)
    try:
        (count,) = struct.unpack_from("<H", data, off)
        off += 2
        for _ in range(count):
            name = data[off + 1:off + 1 + data[off]].decode()
            off += 1 + data[off]
            dt = np.dtype(data[off + 1:off + 1 + data[off]].decode())
            off += 1 + data[off]
            ndim = data[off]
            shape = struct.unpack_from(f"<{ndim}Q", data, off + 1)
            off += 1 + 8 * ndim
            if dt.kind not in _FEAT_DTYPE_KINDS:
                raise ValueError(f"feature blob array {name!r} has dtype {dt}")
            count_items = int(np.prod(shape, dtype=object)) if ndim else 1
            nb = count_items * dt.itemsize
            if off + nb > len(data):
                raise ValueError(f"feature blob of {len(data)} bytes ends inside its {name}")
            arrays[name] = np.frombuffer(data, dt, count_items, off).reshape(shape).copy()
            off += nb
    except (struct.error, IndexError, UnicodeDecodeError, TypeError) as exc:
        raise ValueError(f"feature blob of {len(data)} bytes is truncated or garbled ({exc})") from None
    if off != len(data):
        raise ValueError(f"feature blob has {len(data) - off} bytes after its arrays")
    try:
        return LocalFeatures.from_arrays(arrays)
    except KeyError as exc:
        raise ValueError(f"feature blob: {exc.args[0]}") from None


def _unpack_fixed_features(data: bytes) -> LocalFeatures:
    """A blob of the fixed layout stores held before :func:`pack_features` wrote named arrays."""
    if len(data) < _FEAT_HEAD.size:
        raise ValueError(f"feature blob of {len(data)} bytes is shorter than its header")
    kind_i, has_d, has_c, n, h, w, *white = _FEAT_HEAD.unpack_from(data)
    if kind_i >= len(FEATURE_KINDS):
        raise ValueError(f"feature blob names kind {kind_i}, known are {FEATURE_KINDS}")
    kind = FEATURE_KINDS[kind_i]
    width, dtype = {"orb": (32, np.uint8), "sift": (128, np.float32)}[kind]
    sizes = [("keypoints", np.float32, (n, 2)), ("descriptors", dtype, (n, width))]
    if has_d:
        sizes.append(("depth", np.float32, (n,)))
    if has_c:
        sizes.append(("colours", np.uint8, (n, 3)))
    out, off = {}, _FEAT_HEAD.size
    for name, dt, shape in sizes:
        nb = int(np.prod(shape)) * np.dtype(dt).itemsize
        if off + nb > len(data):
            raise ValueError(f"feature blob of {len(data)} bytes ends inside its {name}")
        out[name] = np.frombuffer(data, dt, int(np.prod(shape)), off).reshape(shape).copy()
        off += nb
    if off != len(data):
        raise ValueError(f"feature blob has {len(data) - off} bytes after its arrays")
    if has_c:
        out["white"] = np.array(white, np.float32)
    return LocalFeatures(kind=kind, image_size=(h, w), **out)
