"""Any image folder + a TUM-format pose file -> FrameRecords.

Expected layout::

    IMAGES/            *.png / *.jpg / ... (natural name order: img2 < img10)
    POSES.txt          TUM trajectory: "timestamp tx ty tz qx qy qz qw" per line,
                       '#' starts a comment; seconds, metres, world <- camera

Matching (``match=``):

- ``'order'`` (default): image i (in name order) gets pose row i and the row's
  timestamp as its stamp. The file must have exactly one row per image.
- ``'timestamp'``: each image's stem is its time (``stem * stamp_scale``
  seconds; e.g. ``stamp_scale=1e-9`` for nanosecond names). The pose is
  interpolated between the bracketing rows (linear position, slerp); images
  outside the pose file's time span are skipped.

Poses are written as given (the file's world and camera axes are kept;
TUM files are usually already z-up worlds). ``K`` (fx, fy, cx, cy) is optional.
"""

from __future__ import annotations



import numpy as np

from bags_tools.converters.common import (
    add_converter_parser,
    RecordStream,
    SizeCheck,
    add_selection_args,
    checked_quats,
    list_images,
    load_image,
    parse_size,
    poses_at,
    read_table,
    resize_image,
    scale_K,
    select,
)
from bags_tools.records import FrameRecord

NAME = "folder"
MATCHES = ("order", "timestamp")


def iter_records(
    path,
    poses,
    *,
    match: str = "order",
    env: str | None = None,
    stamp_scale: float = 1.0,
    K: tuple[float, float, float, float] | None = None,
    start: int = 0,
    step: int = 1,
    limit: int | None = None,
    resize: tuple[int, int] | None = None,
) -> RecordStream:
    """FrameRecords of ``path`` (image folder) posed by the TUM file ``poses`` (see module doc)."""
    if match not in MATCHES:
        raise ValueError(f"match must be one of {MATCHES}, got {match!r}")
    files = list_images(path, "image folder")
    table = read_table(poses, 8, "TUM pose file", min_rows=1 if match == "order" else 2)
    table[:, 4:] = checked_quats(table[:, 4:], f"TUM pose file {poses}")
    if match == "order":
        if table.shape[0] != len(files):
            raise ValueError(
                f"TUM pose file {poses} has {table.shape[0]} rows but {path} has {len(files)} images "
                "(match=order needs one row per image)"
            )
        stamps = table[:, 0]
        bad = np.flatnonzero(np.diff(stamps) <= 0)
        if bad.size:
            raise ValueError(f"TUM pose file {poses} row {bad[0] + 2}: timestamp does not increase")
        pose_list = [table[i, 1:].copy() for i in range(len(files))]
        usable = list(range(len(files)))
    else:
        if not np.isfinite(stamp_scale) or stamp_scale <= 0:
            raise ValueError(f"stamp_scale must be > 0, got {stamp_scale}")
        stamps = []
        for f in files:
            try:
                stamps.append(float(f.stem) * stamp_scale)
            except ValueError:
                raise ValueError(f"image name {f.name} is not a timestamp (match=timestamp)") from None
        order = np.argsort(stamps, kind="stable")
        files = [files[i] for i in order]
        stamps = np.asarray(stamps)[order]
        if np.any(np.diff(stamps) <= 0):
            raise ValueError(f"two images in {path} have the same timestamp")
        pose_list = poses_at(stamps, table[:, 0], table[:, 1:])
        usable = [i for i, p in enumerate(pose_list) if p is not None]
    chosen = select(usable, start, step, limit)
    if not chosen:
        raise ValueError(f"no image of {path} could be matched to a pose in {poses} (or the selection is empty)")
    name = env or files[0].parent.name
    Kmat = None
    if K is not None:
        fx, fy, cx, cy = (float(v) for v in K)
        Kmat = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def gen():
        check = SizeCheck()
        for i in chosen:
            img = load_image(files[i])
            src = (img.shape[1], img.shape[0])
            img = check(resize_image(img, resize), files[i])
            yield FrameRecord(stamp=float(stamps[i]), env=name, image=img, index=i,
                              pose=pose_list[i], K=None if Kmat is None else scale_K(Kmat, src, resize),
                              frame_id="camera", extra={"file": str(files[i])})

    stream = RecordStream(gen(), len(chosen))
    stream.skipped = len(files) - len(usable)
    return stream


def _parse_K(text):
    if text is None:
        return None
    vals = [v for v in text.replace(",", " ").split() if v]
    if len(vals) != 4:
        raise ValueError(f"--K needs 4 numbers fx,fy,cx,cy, got {text!r}")
    return tuple(float(v) for v in vals)


def add_input_arguments(p) -> None:
    p.add_argument("images", help="image folder")
    p.add_argument("poses", help="TUM pose file (timestamp tx ty tz qx qy qz qw)")
    p.add_argument("--match", choices=MATCHES, default="order", help="pair images and poses by order or timestamp")
    p.add_argument("--stamp-scale", type=float, default=1.0,
                   help="seconds per unit of an image name (match=timestamp), e.g. 1e-9")
    p.add_argument("--env", default=None, help="environment name (default: image folder name)")
    p.add_argument("--K", default=None, help="intrinsics fx,fy,cx,cy of the images")
    add_selection_args(p)
    p.add_argument("--resize", default=None, help="WIDTHxHEIGHT")


def records_from_args(a) -> RecordStream:
    return iter_records(a.images, a.poses, match=a.match, env=a.env, stamp_scale=a.stamp_scale,
                        K=_parse_K(a.K), start=a.start, step=a.step, limit=a.limit,
                        resize=parse_size(a.resize))



def add_parser(subparsers):
    return add_converter_parser(subparsers, NAME, "image folder + TUM pose file -> bag", __doc__, add_input_arguments, records_from_args, skipped_what="pose file's")
