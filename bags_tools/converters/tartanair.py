"""TartanAir trajectory folder -> FrameRecords (RGB, depth, pose, K).

Expected layout (TartanAir's own)::

    TRAJ/
      image_left/000000_left.png, 000001_left.png, ...      640x480 RGB
      depth_left/000000_left_depth.npy, ...                 float32 (480, 640), metres
      pose_left.txt        one line per image: tx ty tz qx qy qz qw (NED)

Line i of pose_left.txt belongs to image i (NNNNNN = i). depth_left/ is
optional (``depth=False`` skips it); when used every image needs its .npy.

Intrinsics: fx = fy = 320, cx = 320, cy = 240 at 640x480. With ``resize=(W, H)``
they are scaled with pixel centres at integer coordinates:
``fx' = fx W/640, cx' = (cx + 0.5) W/640 - 0.5`` (same for y with H/480); depth is
resized nearest-neighbour.

Axes. TartanAir poses are world <- camera body in NED: world x north, y east,
z down; body x forward, y right, z down. They are converted to ROS
conventions (REP 103): world ENU (x east, y north, z up) and body FLU
(x forward, y left, z up):

    R_ros = A R_ned B,   t_ros = A t_ned,
    A = [[0,1,0],[1,0,0],[0,0,-1]]   (NED coords -> ENU coords)
    B = diag(1,-1,-1)                (FLU coords -> FRD coords)

i.e. ``t_ros = (ty, tx, -tz)`` and yaw_ros = 90 deg - yaw_ned. Relative poses
between frames (what labels use) are the same rigid motions as in NED. The
optical camera frame (z forward, x right, y down), which covisibility labels
need, is ``R_ros @ [[0,0,1],[-1,0,0],[0,-1,0]]`` (columns: optical axes in FLU).

Stamps are fixed-rate: frame k (written order) at ``start_stamp + k / rate``.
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
    read_table,
    require_dir,
    require_file,
    resize_depth,
    resize_image,
    rotate_frames,
    scale_K,
    select,
)
from bags_tools.records import FrameRecord

NAME = "tartanair"
K_640x480 = np.array([[320.0, 0.0, 320.0], [0.0, 320.0, 240.0], [0.0, 0.0, 1.0]])
NATIVE_SIZE = (640, 480)
A_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def ned_to_ros(poses_ned: np.ndarray) -> np.ndarray:
    """(N, 7) TartanAir NED poses -> ENU-world / FLU-body poses (see module doc)."""
    p = np.asarray(poses_ned, dtype=np.float64).reshape(-1, 7)
    return rotate_frames(p, A_NED_TO_ENU, B_FLU_TO_FRD)


def iter_records(
    path,
    *,
    env: str | None = None,
    depth: bool = True,
    start: int = 0,
    step: int = 1,
    limit: int | None = None,
    rate: float = 10.0,
    start_stamp: float = 1.0,
    resize: tuple[int, int] | None = None,
) -> RecordStream:
    """FrameRecords of one TartanAir trajectory (env defaults to the folder name)."""
    root = require_dir(path, "TartanAir trajectory folder")
    if rate <= 0 or not np.isfinite(rate):
        raise ValueError(f"rate must be > 0 Hz, got {rate}")
    images = list_images(root / "image_left", "TartanAir image_left folder")
    pose_file = require_file(root / "pose_left.txt", "TartanAir pose file")
    table = read_table(pose_file, 7, "TartanAir pose file")
    if table.shape[0] < len(images):
        raise ValueError(
            f"TartanAir pose file {pose_file} has {table.shape[0]} rows but image_left has "
            f"{len(images)} images (need one pose per image)"
        )
    table[:, 3:] = checked_quats(table[:, 3:], f"TartanAir pose file {pose_file}")
    poses = ned_to_ros(table)
    # Frame numbers come from the file names, so pose line i always matches NNNNNN = i.
    numbers = []
    for f in images:
        stem = f.name.split("_")[0]
        if not stem.isdigit():
            raise ValueError(f"TartanAir image name {f.name} does not start with a frame number")
        numbers.append(int(stem))
    depth_dir = root / "depth_left"
    if depth:
        require_dir(depth_dir, "TartanAir depth_left folder (pass depth=False / --no-depth to skip)")
    chosen = select(range(len(images)), start, step, limit)
    if not chosen:
        raise ValueError(f"frame selection start={start} step={step} is empty ({len(images)} frames)")
    for i in chosen:
        if numbers[i] >= table.shape[0]:
            raise ValueError(f"{images[i].name}: no line {numbers[i] + 1} in {pose_file}")
        if depth:
            require_file(depth_dir / f"{numbers[i]:06d}_left_depth.npy", "TartanAir depth file")
    name = env or root.name

    def gen():
        check = SizeCheck()
        for k, i in enumerate(chosen):
            f, n = images[i], numbers[i]
            img = load_image(f)
            src = (img.shape[1], img.shape[0])
            img = check(resize_image(img, resize), f)
            d = None
            if depth:
                dp = depth_dir / f"{n:06d}_left_depth.npy"
                try:
                    d = np.load(dp, allow_pickle=False)
                except (ValueError, OSError) as e:
                    raise ValueError(f"cannot read TartanAir depth {dp}: {e}") from None
                if d.shape != (src[1], src[0]) or not np.issubdtype(d.dtype, np.floating):
                    raise ValueError(f"depth {dp} is {d.dtype} {d.shape}, expected float {(src[1], src[0])}")
                d = resize_depth(d.astype(np.float32), resize)
            K = scale_K(scale_K(K_640x480, NATIVE_SIZE, src), src, resize)
            yield FrameRecord(stamp=start_stamp + k / rate, env=name, image=img, index=n,
                              pose=poses[n].copy(), depth=d, K=K, frame_id="camera",
                              extra={"file": str(f)})

    return RecordStream(gen(), len(chosen))


def add_input_arguments(p) -> None:
    p.add_argument("traj", help="TartanAir trajectory folder (image_left/, depth_left/, pose_left.txt)")
    p.add_argument("--env", default=None, help="environment name (default: folder name)")
    p.add_argument("--no-depth", action="store_true", help="do not write depth images")
    add_selection_args(p)
    p.add_argument("--rate", type=float, default=10.0, help="fixed frame rate of the stamps, Hz")
    p.add_argument("--start-stamp", type=float, default=1.0, help="stamp of the first frame, s")
    p.add_argument("--resize", default=None, help="WIDTHxHEIGHT (K scaled accordingly)")


def records_from_args(a) -> RecordStream:
    return iter_records(a.traj, env=a.env, depth=not a.no_depth, start=a.start, step=a.step,
                        limit=a.limit, rate=a.rate, start_stamp=a.start_stamp,
                        resize=parse_size(a.resize))


def add_parser(subparsers):
    return add_converter_parser(subparsers, NAME, "TartanAir trajectory -> bag", __doc__, add_input_arguments, records_from_args)
