"""Shared pieces of the data-set converters: file checks, image loading, pose tables, CLI glue."""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from airloop_core.geometry import interpolate_pose, quat_normalize, quat_to_matrix, matrix_to_quat
from bags_tools.frames import write_bag
from bags_tools.progress import summary_line

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")


# ------------------------------------------------------------------ files


def require_dir(path, what: str) -> Path:
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"missing {what}: {p} is not a folder" if p.exists() else f"missing {what}: {p}")
    return p


def require_file(path, what: str) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"missing {what}: {p}")
    return p


def _natural_key(name: str):
    # "img2" < "img10": compare digit runs as numbers.
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def list_images(folder, what: str = "image folder", exts: Sequence[str] = IMAGE_EXTS) -> list[Path]:
    """Image files of a folder in natural name order; FileNotFoundError when there are none."""
    d = require_dir(folder, what)
    files = [p for p in d.iterdir() if p.is_file() and p.suffix.lower() in exts]
    if not files:
        raise FileNotFoundError(f"no images ({', '.join(exts)}) in {what} {d}")
    return sorted(files, key=lambda p: _natural_key(p.name))


def select(items: Sequence, start: int = 0, step: int = 1, limit: int | None = None) -> list:
    """``items[start::step][:limit]`` with argument checks."""
    if start < 0 or step < 1 or (limit is not None and limit < 1):
        raise ValueError(f"need start >= 0, step >= 1, limit >= 1; got start={start} step={step} limit={limit}")
    out = list(items)[start::step]
    return out if limit is None else out[:limit]


# ------------------------------------------------------------------ images

# Top-left 2x2 pattern -> OpenCV conversion (the *RGGB*-style aliases name the
# pattern as it appears in the image, unlike the legacy BayerBG names).
_BAYER = {
    "rggb": cv2.COLOR_BayerRGGB2RGB,
    "grbg": cv2.COLOR_BayerGRBG2RGB,
    "gbrg": cv2.COLOR_BayerGBRG2RGB,
    "bggr": cv2.COLOR_BayerBGGR2RGB,
}
BAYER_PATTERNS = ("none", *_BAYER)


def load_image(path, *, demosaic: str = "none", keep_mono: bool = False) -> np.ndarray:
    """Read an image file as uint8 ``(H, W, 3)`` RGB.

    A single-channel file is demosaiced when ``demosaic`` names its Bayer
    pattern, else kept ``(H, W)`` if ``keep_mono`` or replicated to 3 channels.
    16-bit files are scaled to 8 bit (``>> 8``).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"missing image: {p}")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot read image {p} (not a readable image file)")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise ValueError(f"image {p} has unsupported dtype {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        if demosaic != "none":
            if demosaic not in _BAYER:
                raise ValueError(f"unknown Bayer pattern {demosaic!r}; choose from {BAYER_PATTERNS}")
            return cv2.cvtColor(img, _BAYER[demosaic])
        return img if keep_mono else np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def parse_size(text: str | None) -> tuple[int, int] | None:
    """``"WxH"`` -> (W, H)."""
    if text is None:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ValueError(f"size must look like WIDTHxHEIGHT (e.g. 160x120), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def resize_image(img: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    if size is None or (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)


def resize_depth(depth: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    # Nearest (pixel-centre exact) so no depth is invented between surfaces.
    if size is None or (depth.shape[1], depth.shape[0]) == tuple(size):
        return depth
    return cv2.resize(depth, tuple(size), interpolation=cv2.INTER_NEAREST_EXACT)


def scale_K(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int] | None) -> np.ndarray:
    """Intrinsics after resizing (W, H) ``src_size`` -> ``dst_size``.

    Pixel centres at integer coordinates (cv2.resize's convention):
    ``fx' = sx fx``, ``cx' = sx (cx + 0.5) - 0.5`` (same for y with sy).
    """
    K = np.asarray(K, dtype=np.float64).copy()
    if dst_size is None or tuple(dst_size) == tuple(src_size):
        return K
    sx, sy = dst_size[0] / src_size[0], dst_size[1] / src_size[1]
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return K


class SizeCheck:
    """Refuses a frame whose size differs from the first one, naming the file."""

    def __init__(self):
        self.shape = None
        self.first = None

    def __call__(self, img: np.ndarray, source) -> np.ndarray:
        if self.shape is None:
            self.shape, self.first = img.shape, source
        elif img.shape != self.shape:
            raise ValueError(
                f"mixed image sizes: {source} is {img.shape[1]}x{img.shape[0]} but {self.first} is "
                f"{self.shape[1]}x{self.shape[0]} (pass --resize WxH to convert them to one size)"
            )
        return img


# ------------------------------------------------------------------ poses


def read_table(path, ncols: int, what: str, *, min_rows: int = 1) -> np.ndarray:
    """Whitespace/comma separated float table (``#`` comments) -> (N, ncols) float64.

    Raises ValueError naming the file and line for a wrong column count, a
    non-number or NaN/inf, and when there are fewer than ``min_rows`` rows.
    """
    p = require_file(path, what)
    rows = []
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{what} {p} is not a text file") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != ncols:
            raise ValueError(f"{what} {p} line {lineno}: expected {ncols} numbers, got {len(parts)}")
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise ValueError(f"{what} {p} line {lineno}: not a number in {s!r}") from None
        if not all(np.isfinite(vals)):
            raise ValueError(f"{what} {p} line {lineno}: NaN/inf value in {s!r}")
        rows.append(vals)
    if len(rows) < min_rows:
        raise ValueError(f"{what} {p} has {len(rows)} rows, need at least {min_rows}")
    return np.asarray(rows, dtype=np.float64).reshape(-1, ncols)


def checked_quats(q: np.ndarray, what: str) -> np.ndarray:
    """Row-wise unit quaternions; ValueError naming the first zero-norm row."""
    q = np.asarray(q, dtype=np.float64)
    bad = np.flatnonzero(np.linalg.norm(q, axis=-1) < 1e-12)
    if bad.size:
        raise ValueError(f"{what}: row {int(bad[0]) + 1} has a zero quaternion")
    return quat_normalize(q)


def rotate_frames(poses: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Change of world and body axes: ``R' = A R B``, ``t' = A t`` for (N, 7) poses.

    ``A`` maps old-world coordinates to new-world coordinates and ``B`` maps
    new-body coordinates to old-body coordinates (both proper rotations).
    """
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 7)
    R = quat_to_matrix(p[:, 3:])
    Rn = A[None] @ R @ B[None]
    out = np.empty_like(p)
    out[:, :3] = p[:, :3] @ A.T
    out[:, 3:] = np.array([matrix_to_quat(r) for r in Rn])
    return out


def poses_at(times: np.ndarray, track_t: np.ndarray, track_p: np.ndarray) -> list[np.ndarray | None]:
    """Interpolated pose (linear position, slerp) at each time; None outside the track.

    Times are taken relative to ``track_t[0]`` so epoch-sized stamps keep
    sub-microsecond resolution in float64.
    """
    track_t = np.asarray(track_t, dtype=np.float64)
    if track_t.size > 1 and np.any(np.diff(track_t) <= 0):
        i = int(np.flatnonzero(np.diff(track_t) <= 0)[0])
        raise ValueError(f"pose timestamps must strictly increase (row {i + 2} is not after row {i + 1})")
    t0 = track_t[0]
    rel = track_t - t0
    out = []
    for t in np.asarray(times, dtype=np.float64):
        if t < track_t[0] or t > track_t[-1]:
            out.append(None)
        else:
            out.append(interpolate_pose(t - t0, rel, track_p))
    return out


# ------------------------------------------------------------------ CLI glue


class SpecError(ValueError):
    """A bad command line inside a ``multi`` spec."""


class RaisingParser(argparse.ArgumentParser):
    """ArgumentParser that raises SpecError instead of exiting (used for multi specs)."""

    def error(self, message):
        raise SpecError(f"{self.prog}: {message}")

    def exit(self, status=0, message=None):
        if status:
            raise SpecError(f"{self.prog}: {(message or '').strip()}")
        raise SpecError(f"{self.prog}: help requested inside a multi spec")


def add_selection_args(p: argparse.ArgumentParser, what: str = "frames") -> None:
    p.add_argument("--start", type=int, default=0, help=f"skip the first N {what}")
    p.add_argument("--step", type=int, default=1, help=f"keep every K-th {what[:-1]}")
    p.add_argument("--limit", type=int, default=None, help=f"keep at most N {what}")


def add_output_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output rosbag2 folder (must not exist unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    p.add_argument("--compressed", choices=("png", "jpeg"), default=None,
                   help="write sensor_msgs/CompressedImage (png lossless, jpeg lossy) instead of Image")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def write_and_report(records: Iterable, args, total: int | None = None) -> dict[str, int]:
    """write_bag with the common output options, then print the summary line."""
    if total is None:
        total = getattr(records, "total", None)
    counts = write_bag(
        records, args.out, overwrite=args.overwrite, compressed=args.compressed or False,
        total=total, quiet=args.quiet,
    )
    print(summary_line(args.out, counts), file=sys.stdout)
    return counts


class RecordStream:
    """Iterator of FrameRecords that knows how many it will yield (``total``, or None).

    Converters validate their input eagerly (so a missing file fails at call
    time, before any output exists) and return one of these lazily loading frames.
    """

    def __init__(self, gen: Iterator, total: int | None):
        self._gen, self.total = gen, total

    def __iter__(self):
        return self

    def __next__(self):
        return next(self._gen)


def add_converter_parser(subparsers, name: str, help: str, doc: str, add_inputs, records_from_args,
                         skipped_what: str | None = None) -> argparse.ArgumentParser:
    """The ``convert <name>`` subcommand shared by the file-based converters.

    ``add_inputs(p)`` adds the converter's own arguments; ``records_from_args(a)``
    builds its record stream. ``skipped_what`` names the time span outside of
    which a converter drops images (the count is printed as a note).
    """
    p = subparsers.add_parser(name, help=help, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_inputs(p)
    add_output_args(p)

    def run(a):
        stream = records_from_args(a)
        skipped = getattr(stream, "skipped", 0)
        if skipped_what and skipped:
            print(f"note: skipped {skipped} image(s) outside the {skipped_what} time span", file=sys.stderr)
        return write_and_report(stream, a)
    p.set_defaults(func=run)
    return p
