"""Nordland (season folders of frame-aligned images) -> FrameRecords.

Expected layout::

    ROOT/
      summer/images-00010.png, images-00020.png, ...
      winter/images-00010.png, ...          (same file names: same places)
      [spring/, fall/ likewise]

Each season folder is one environment (env = folder name). Seasons are written
in the order given, by default the natural order spring, summer, fall, winter
(other folder names after them, alphabetically).

Ground truth is the position along the 1-D route: frame ``index`` is the
ordinal of the file in the season's sorted listing (images-00010.png -> 0,
images-00020.png -> 1, ...; the same for every season, which is checked), and
its pose is ``[index * spacing, 0, 0, 0, 0, 0, 1]`` (straight along +x, yaw 0).
Hence ``|x_a - x_b| = spacing * |index_a - index_b|`` and a PoseLabeler with
``pos_dist = P * spacing, neg_dist = N * spacing`` gives exactly the labels of
FrameOffsetLabeler(P, N). ``spacing`` (default 1 m) is nominal, not metric.

Stamps are fixed-rate: the k-th written frame (counting across seasons) is at
``start_stamp + k / rate`` seconds.
"""

from __future__ import annotations


import numpy as np

from bags_tools.converters.common import (
    add_converter_parser,
    RecordStream,
    SizeCheck,
    add_selection_args,
    list_images,
    load_image,
    parse_size,
    require_dir,
    resize_image,
    select,
)
from bags_tools.records import FrameRecord

NAME = "nordland"
SEASON_ORDER = ("spring", "summer", "fall", "winter")


def _season_key(name: str):
    return (SEASON_ORDER.index(name), "") if name in SEASON_ORDER else (len(SEASON_ORDER), name)


def find_seasons(root) -> list[str]:
    """Season sub-folders of ``root`` (folders holding images) in natural season order."""
    r = require_dir(root, "Nordland root folder")
    names = [p.name for p in r.iterdir() if p.is_dir() and any(p.glob("*.png"))]
    if not names:
        raise FileNotFoundError(f"no season folders with .png images in Nordland root {r}")
    return sorted(names, key=_season_key)


def iter_records(
    path,
    *,
    seasons: list[str] | None = None,
    start: int = 0,
    step: int = 1,
    limit: int | None = None,
    rate: float = 10.0,
    spacing: float = 1.0,
    start_stamp: float = 1.0,
    resize: tuple[int, int] | None = None,
) -> RecordStream:
    """FrameRecords of the chosen seasons, one after the other (see module doc).

    ``start/step/limit`` select frames along the route (the same places for
    every season); ``resize`` is (W, H).
    """
    root = require_dir(path, "Nordland root folder")
    if rate <= 0 or not np.isfinite(rate):
        raise ValueError(f"rate must be > 0 Hz, got {rate}")
    if spacing <= 0 or not np.isfinite(spacing):
        raise ValueError(f"spacing must be > 0 m, got {spacing}")
    seasons = list(seasons) if seasons else find_seasons(root)
    listings = {}
    for s in seasons:
        files = [p for p in list_images(root / s, f"Nordland season folder '{s}'") if p.suffix == ".png"]
        listings[s] = files
    ref_season = seasons[0]
    ref_names = [p.name for p in listings[ref_season]]
    for s in seasons[1:]:
        names = [p.name for p in listings[s]]
        if names != ref_names:
            missing = sorted(set(ref_names) - set(names)) or sorted(set(names) - set(ref_names))
            where = s if set(ref_names) - set(names) else ref_season
            raise FileNotFoundError(
                f"Nordland seasons are not frame-aligned: {root / where / missing[0]} is missing"
                if missing else f"Nordland seasons '{ref_season}' and '{s}' list files in different order"
            )
    indices = select(range(len(ref_names)), start, step, limit)
    if not indices:
        raise ValueError(f"frame selection start={start} step={step} is empty ({len(ref_names)} frames)")
    total = len(indices) * len(seasons)

    def gen():
        k = 0
        check = SizeCheck()
        for s in seasons:
            for i in indices:
                f = listings[s][i]
                img = check(resize_image(load_image(f), resize), f)
                yield FrameRecord(
                    stamp=start_stamp + k / rate,
                    env=s,
                    image=img,
                    index=i,
                    pose=np.array([i * spacing, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
                    frame_id="camera",
                    extra={"file": str(f)},
                )
                k += 1

    return RecordStream(gen(), total)


def add_input_arguments(p) -> None:
    p.add_argument("root", help="Nordland root folder (holding season folders)")
    p.add_argument("--seasons", default=None,
                   help="comma-separated season folders in stream order (default: all, spring..winter)")
    add_selection_args(p)
    p.add_argument("--rate", type=float, default=10.0, help="fixed frame rate of the stamps, Hz")
    p.add_argument("--spacing", type=float, default=1.0, help="route metres per frame index")
    p.add_argument("--start-stamp", type=float, default=1.0, help="stamp of the first frame, s")
    p.add_argument("--resize", default=None, help="WIDTHxHEIGHT")


def records_from_args(a) -> RecordStream:
    seasons = [s.strip() for s in a.seasons.split(",") if s.strip()] if a.seasons else None
    return iter_records(a.root, seasons=seasons, start=a.start, step=a.step, limit=a.limit,
                        rate=a.rate, spacing=a.spacing, start_stamp=a.start_stamp,
                        resize=parse_size(a.resize))


def add_parser(subparsers):
    return add_converter_parser(subparsers, NAME, "Nordland season folders -> bag", __doc__, add_input_arguments, records_from_args)
