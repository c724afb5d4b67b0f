"""Oxford RobotCar run (timestamp-named images + INS csv) -> FrameRecords.

Expected layout (as downloaded, per run)::

    RUN/                                   e.g. 2014-12-09-13-21-02
      stereo/centre/1418132416737115.png   image files named by UNIX time in microseconds
      gps/ins.csv                          INS at ~50 Hz

(``images=`` / ``ins=`` choose other relative paths, e.g. ``mono_left``.)
ins.csv has a header row naming its columns as the Oxford RobotCar SDK writes
them; used are ``timestamp`` (microseconds), ``northing``, ``easting``, ``down``
(metres, UTM) and ``roll``, ``pitch``, ``yaw`` (radians, body FRD in NED, ZYX:
``R = Rz(yaw) Ry(pitch) Rx(roll)``). Other columns (ins_status, latitude, ...)
are ignored.

Poses: each INS row becomes an ENU-world / FLU-body pose (REP 103):
``x = easting, y = northing, z = -down``, ``R_ros = A R_ned B`` with
``A = [[0,1,0],[1,0,0],[0,0,-1]]``, ``B = diag(1,-1,-1)``, so
``yaw_ros = wrap(90 deg - yaw_ins)`` in [-180, 180). The pose at an image's
time is interpolated between the two bracketing INS rows (linear position,
slerp orientation: the short arc, so 179 deg -> -179 deg passes through 180,
never through 0). Images outside the INS time span are skipped
(``skipped`` attribute of the returned stream counts them).

Stamps are the image times (file name / 1e6, seconds). Raw RobotCar images
are Bayer mosaics: ``demosaic='gbrg'`` for stereo, ``'rggb'`` for mono
cameras (the SDK's patterns); already-colour images need ``'none'``.
"""

from __future__ import annotations


import csv

import numpy as np

from airloop_core.geometry import wrap_angle_deg, yaw_from_quat
from bags_tools.converters.common import (
    add_converter_parser,
    BAYER_PATTERNS,
    RecordStream,
    SizeCheck,
    add_selection_args,
    list_images,
    load_image,
    parse_size,
    poses_at,
    require_dir,
    require_file,
    resize_image,
    rotate_frames,
    select,
)
from bags_tools.records import FrameRecord

NAME = "robotcar"
INS_COLUMNS = ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw")
A_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def _quat_zyx(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) of ``Rz(yaw) Ry(pitch) Rx(roll)`` (scalar last)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ], axis=-1)


def read_ins(path) -> tuple[np.ndarray, np.ndarray]:
    """ins.csv -> (times (N,) seconds, ROS poses (N, 7)); ValueError naming the bad line."""
    p = require_file(path, "RobotCar INS csv")
    with open(p, newline="") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip().lower() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"RobotCar INS csv {p} is empty") from None
        missing = [c for c in INS_COLUMNS if c not in header]
        if missing:
            raise ValueError(f"RobotCar INS csv {p} lacks column(s) {missing} (header: {header})")
        cols = [header.index(c) for c in INS_COLUMNS]
        rows = []
        for lineno, row in enumerate(reader, 2):
            if not row or not "".join(row).strip():
                continue
            try:
                vals = [float(row[c]) for c in cols]
            except (IndexError, ValueError):
                raise ValueError(f"RobotCar INS csv {p} line {lineno}: missing or non-numeric value") from None
            if not all(np.isfinite(vals)):
                raise ValueError(f"RobotCar INS csv {p} line {lineno}: NaN/inf value")
            rows.append(vals)
    if len(rows) < 2:
        raise ValueError(f"RobotCar INS csv {p} has {len(rows)} data rows, need at least 2 to interpolate")
    a = np.asarray(rows)
    t = a[:, 0] / 1e6
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise ValueError(f"RobotCar INS csv {p} line {bad[0] + 3}: timestamp does not increase")
    ned = np.empty((a.shape[0], 7))
    ned[:, 0], ned[:, 1], ned[:, 2] = a[:, 1], a[:, 2], a[:, 3]
    ned[:, 3:] = _quat_zyx(a[:, 4], a[:, 5], a[:, 6])
    return t, rotate_frames(ned, A_NED_TO_ENU, B_FLU_TO_FRD)


def iter_records(
    path,
    *,
    images: str = "stereo/centre",
    ins: str = "gps/ins.csv",
    env: str | None = None,
    demosaic: str = "none",
    start: int = 0,
    step: int = 1,
    limit: int | None = None,
    resize: tuple[int, int] | None = None,
) -> RecordStream:
    """FrameRecords of one run (env defaults to the run folder's name); see module doc."""
    root = require_dir(path, "RobotCar run folder")
    if demosaic not in BAYER_PATTERNS:
        raise ValueError(f"demosaic must be one of {BAYER_PATTERNS}, got {demosaic!r}")
    files = list_images(root / images, "RobotCar image folder")
    stamps = []
    for f in files:
        if not f.stem.isdigit():
            raise ValueError(f"RobotCar image name {f.name} is not a microsecond timestamp")
        stamps.append(int(f.stem) / 1e6)
    order = np.argsort(stamps, kind="stable")
    files = [files[i] for i in order]
    stamps = np.asarray(stamps)[order]
    t_ins, p_ins = read_ins(root / ins)
    poses = poses_at(stamps, t_ins, p_ins)
    usable = [i for i, p in enumerate(poses) if p is not None]
    chosen = select(usable, start, step, limit)
    if not chosen:
        raise ValueError(
            f"no RobotCar image of {root / images} lies inside the INS time span "
            f"[{t_ins[0]:.6f}, {t_ins[-1]:.6f}] s (or the selection is empty)"
        )
    name = env or root.name

    def gen():
        check = SizeCheck()
        for i in chosen:
            img = check(resize_image(load_image(files[i], demosaic=demosaic), resize), files[i])
            pose = poses[i]
            yield FrameRecord(
                stamp=float(stamps[i]), env=name, image=img, index=i, pose=pose,
                frame_id="camera",
                extra={"file": str(files[i]),
                       "yaw_deg": wrap_angle_deg(np.degrees(yaw_from_quat(pose[3:])))},
            )

    stream = RecordStream(gen(), len(chosen))
    stream.skipped = len(files) - len(usable)
    return stream


def add_input_arguments(p) -> None:
    p.add_argument("run", help="RobotCar run folder")
    p.add_argument("--images", default="stereo/centre", help="image folder relative to the run")
    p.add_argument("--ins", default="gps/ins.csv", help="INS csv relative to the run")
    p.add_argument("--env", default=None, help="environment name (default: run folder name)")
    p.add_argument("--demosaic", choices=BAYER_PATTERNS, default="none",
                   help="Bayer pattern of raw images (RobotCar stereo: gbrg, mono: rggb)")
    add_selection_args(p)
    p.add_argument("--resize", default=None, help="WIDTHxHEIGHT")


def records_from_args(a) -> RecordStream:
    return iter_records(a.run, images=a.images, ins=a.ins, env=a.env, demosaic=a.demosaic,
                        start=a.start, step=a.step, limit=a.limit, resize=parse_size(a.resize))



def add_parser(subparsers):
    return add_converter_parser(subparsers, NAME, "Oxford RobotCar run (images + INS) -> bag", __doc__, add_input_arguments, records_from_args, skipped_what="INS")
