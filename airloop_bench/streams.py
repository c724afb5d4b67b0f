"""Input streams: bags, data-set folders (via bags_tools converters) and the synthetic world.

Every source becomes an ordered list of environments of FrameRecords, in the
order their first frame appears in the stream (the lifelong order). A
``Source`` also carries which ground truth its test labels use:

* ``'offset'``: position along a 1-D route (``FrameRecord.index``), Nordland;
* ``'pose'``: distance + heading between ``FrameRecord.pose`` (synthetic, RobotCar-like);
* ``'explicit'``: a query-vs-database list (the corridor's ground_truth_new.npy).
"""

from __future__ import annotations

import importlib
import io
import numbers
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bags_tools.records import FrameRecord

LABEL_KINDS = ("offset", "pose", "explicit")


@dataclass
class Source:
    """An ordered lifelong stream, grouped by environment."""

    name: str
    envs: list[tuple[str, list[FrameRecord]]]
    label_kind: str
    notes: list[str] = field(default_factory=list)
    # explicit ground truth (corridor): env -> (query records, Q x D bool matrix against the env's records)
    explicit: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.label_kind not in LABEL_KINDS:
            raise ValueError(f"label_kind must be one of {LABEL_KINDS}, got {self.label_kind!r}")
        if not self.envs:
            raise ValueError(f"source {self.name!r} holds no frames")


def group_by_env(records) -> list[tuple[str, list[FrameRecord]]]:
    """Group records by ``env`` in order of first appearance.

    An environment that reappears after another one started is refused: the
    lifelong protocol sees each environment once, contiguously.
    """
    groups: dict[str, list[FrameRecord]] = {}
    last = None
    for r in records:
        if not isinstance(r, FrameRecord):
            raise TypeError(f"stream yielded {type(r).__name__}, expected FrameRecord")
        if r.env != last and r.env in groups:
            raise ValueError(f"environment {r.env!r} reappears after {last!r}: environments must be contiguous")
        groups.setdefault(r.env, []).append(r)
        last = r.env
    return list(groups.items())


def _as_rgb(img: np.ndarray) -> np.ndarray:
    # Bags may hold mono8 (H, W); the model wants (H, W, 3).
    return np.repeat(img[:, :, None], 3, axis=2) if img.ndim == 2 else img


def _normalise(groups):
    for _, recs in groups:
        for r in recs:
            img = _as_rgb(np.asarray(r.image))
            # bag readers hand out read-only buffers; torch wants writable arrays
            r.image = img if img.flags.writeable else img.copy()
    return groups


def _all_have(groups, attr: str) -> bool:
    return all(getattr(r, attr) is not None for _, recs in groups for r in recs)


def _pick_label_kind(groups, requested: str, what: str) -> str:
    if requested == "auto":
        return "pose" if _all_have(groups, "pose") else "offset"
    if requested == "pose" and not _all_have(groups, "pose"):
        raise ValueError(f"{what}: labels 'pose' requested but some frames have no pose")
    if requested not in ("pose", "offset"):
        raise ValueError(f"labels must be 'auto', 'pose' or 'offset', got {requested!r}")
    return requested


def load_bag(bag_dir, *, labels: str = "auto", limit: int | None = None) -> Source:
    """All frames of a bags_tools bag; environments from its /airloop/environment topic."""
    from bags_tools.frames import read_frames

    p = Path(bag_dir)
    if not p.exists():
        raise FileNotFoundError(f"bag not found: {p}")
    groups = _normalise(group_by_env(read_frames(p, limit=limit)))
    if not groups:
        raise ValueError(f"bag {p} holds no image frames")
    kind = _pick_label_kind(groups, labels, f"bag {p}")
    return Source(name=p.name, envs=groups, label_kind=kind)


# What numpy's own pickle of an object array refers to, and nothing else: a file naming any
# other callable is refused before anything is called (the Python docs' "restricting globals").
_NPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): np._core.multiarray.scalar,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
}


class _ArrayOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        try:
            return _NPY_GLOBALS[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(f"it refers to {module}.{name}; only numpy arrays, numbers and "
                                         "lists may appear in a ground-truth file") from None


def _index(v, what: str) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (numbers.Integral, np.integer)):
        raise ValueError(f"{what} must be an integer, got {type(v).__name__} {v!r}")
    return int(v)


def load_match_lists(path) -> list[tuple[int, list[int]]]:
    """Rows ``(query_index, [reference indices])`` of a ground-truth ``.npy`` (the corridor's layout).

    The file is an object array, so its body is a pickle; it is read with an
    unpickler that resolves only numpy's array reconstruction (no other
    callable can run), then checked row by row. Anything else (a ``.npz``,
    another layout, a pickle naming other code) is a ValueError naming the file.
    """
    p = Path(path)
    with open(p, "rb") as fh:
        try:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ValueError(f"unsupported .npy format version {version}")
        except ValueError as e:
            raise ValueError(f"{p}: not a readable .npy array ({e})") from None
        if not dtype.hasobject:
            raise ValueError(f"{p}: expected rows (query_index, [reference indices]) as an object array, "
                             f"got dtype {dtype} shape {shape}")
        try:
            rows = _ArrayOnlyUnpickler(io.BytesIO(fh.read())).load()
        except Exception as e:  # any unpickling failure, including a refused global
            raise ValueError(f"{p}: refused to load: {e}") from None
    if not isinstance(rows, np.ndarray) or rows.shape != shape or rows.ndim != 2 or rows.shape[1] != 2:
        got = rows.shape if isinstance(rows, np.ndarray) else type(rows).__name__
        raise ValueError(f"{p}: expected an (N, 2) array of (query_index, [reference indices]) rows, got {got}")
    out = []
    for k, (qi, matches) in enumerate(rows):
        if not isinstance(matches, (list, tuple, np.ndarray)):
            raise ValueError(f"{p}: row {k}: matches must be a list of indices, got {type(matches).__name__}")
        out.append((_index(qi, f"{p}: row {k} query index"),
                    [_index(m, f"{p}: row {k} reference index") for m in matches]))
    return out


def load_corridor(root) -> Source:
    """Corridor (Milford 2013): train on ``ref``, test ``query`` against ``ref``.

    Single environment; ``ground_truth_new.npy`` rows are ``(query_index,
    [matching ref indices])``. Loaded here directly because the benchmark needs
    the query/reference split, which a FrameRecord stream does not express.
    """
    import cv2

    root = Path(root)
    gt_file = root / "ground_truth_new.npy"
    for need in (root / "ref", root / "query", gt_file):
        if not need.exists():
            raise FileNotFoundError(f"corridor data set incomplete: {need} is missing")

    def read(folder: Path) -> list[FrameRecord]:
        files = sorted(folder.glob("*.jpg"))
        if not files:
            raise FileNotFoundError(f"no .jpg images in {folder}")
        out = []
        for k, f in enumerate(files):
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"cannot decode image {f}")
            out.append(FrameRecord(stamp=float(k), env="corridor", image=img[:, :, ::-1].copy(), index=k))
        return out

    ref, query = read(root / "ref"), read(root / "query")
    rows = load_match_lists(gt_file)
    gt = np.zeros((len(query), len(ref)), dtype=bool)
    for qi, matches in rows:
        if not 0 <= qi < len(query):
            raise ValueError(f"{gt_file}: query index {qi} out of range 0..{len(query) - 1}")
        for m in matches:
            if not 0 <= m < len(ref):
                raise ValueError(f"{gt_file}: reference index {m} out of range 0..{len(ref) - 1}")
            gt[qi, m] = True
    src = Source(name="corridor", envs=[("corridor", ref)], label_kind="explicit",
                 notes=["corridor: single environment (train on ref, test query vs ref with "
                        "ground_truth_new.npy); BWT/FWT are N/A by definition"])
    src.explicit["corridor"] = (query, gt)
    return src


def load_dataset(spec: str, *, limit: int | None = None, step: int = 1) -> Source:
    """``name:path`` -> Source through ``bags_tools.converters.<name>.iter_records``.

    ``nordland:PATH`` uses offset labels; ``corridor:PATH`` is read by
    :func:`load_corridor`; any other converter name gets pose labels when every
    frame has a pose. ``step``/``limit`` subsample frames along the route
    (converters that take them).
    """
    if ":" not in spec:
        raise ValueError(f"--dataset must be NAME:PATH (e.g. nordland:/data/nordland64), got {spec!r}")
    name, path = spec.split(":", 1)
    if not Path(path).exists():
        raise FileNotFoundError(f"data set folder not found: {path}")
    if name == "corridor":
        return load_corridor(path)
    try:
        conv = importlib.import_module(f"bags_tools.converters.{name}")
    except ModuleNotFoundError as e:
        raise ValueError(f"unknown data set converter {name!r} (no bags_tools.converters.{name})") from e
    kwargs = {}
    if step != 1:
        kwargs["step"] = step
    if limit is not None:
        kwargs["limit"] = limit
    groups = _normalise(group_by_env(conv.iter_records(path, **kwargs)))
    kind = "offset" if name == "nordland" else _pick_label_kind(groups, "auto", f"data set {spec}")
    notes = []
    if step != 1 or limit is not None:
        notes.append(f"{name}: frames subsampled along the route (step={step}, limit={limit})")
    return Source(name=name, envs=groups, label_kind=kind, notes=notes)


def load_synth(seed: int, **kwargs) -> Source:
    """The synthetic world of ``bags_tools.synth.world.generate(seed, ...)`` (pose labels)."""
    try:
        world = importlib.import_module("bags_tools.synth.world")
    except ModuleNotFoundError as e:
        raise ValueError("--synth needs bags_tools.synth.world, which is not installed in this checkout") from e
    out = world.generate(seed, **kwargs)
    records = getattr(out, "records", out)
    groups = _normalise(group_by_env(records))
    return Source(name=f"synth{seed}", envs=groups, label_kind="pose")
