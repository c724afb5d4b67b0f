"""Converters: nordland, tartanair, folder, multi (real data where available)."""

from __future__ import annotations

import re
import shutil

import cv2
import numpy as np
import pytest

from airloop_core.geometry import quat_to_matrix
from airloop_core.memory.frame_meta import FrameMeta
from airloop_core.memory.labelers.base import stack_metas
from airloop_core.memory.labelers.depth_camera import ned_to_camera_pose
from airloop_core.memory.labelers.frame_offset import FrameOffsetLabeler
from airloop_core.memory.labelers.pose import PoseLabeler
from bags_tools.converters import folder, multi, nordland, tartanair
from bags_tools.converters.common import scale_K
from bags_tools.frames import read_frames, write_bag
from bags_tools.records import TOPIC_ENVIRONMENT


def rgb(path):
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------- nordland


def test_nordland_pose_labels_equal_frame_offset_labels(shared_data, tmp_path):
    root = shared_data / "nordland64"
    out = tmp_path / "n"
    counts = write_bag(nordland.iter_records(root, start=7, limit=30, rate=2.0), out)
    assert counts[TOPIC_ENVIRONMENT] == 2
    back = list(read_frames(out))
    assert len(back) == 60
    assert [r.env for r in back] == ["summer"] * 30 + ["winter"] * 30
    # stamps: fixed 2 Hz from 1.0 s, continuing across seasons
    assert [r.stamp for r in back] == [1.0 + k / 2.0 for k in range(60)]
    files = sorted((root / "summer").glob("images-*.png"))[7:37]
    for r, f in zip(back[:30], files):
        assert np.array_equal(r.image, rgb(f))
    for r, f in zip(back[30:], files):
        assert np.array_equal(r.image, rgb(root / "winter" / f.name))
    # Frame index from the file name, independently: images-00010 is frame 0, step 10.
    frame_idx = [(int(re.search(r"(\d+)", f.name).group(1)) - 10) // 10 for f in files]
    assert frame_idx[0] == 7
    for season in (back[:30], back[30:]):
        metas_pose = [FrameMeta(id=k, stamp=r.stamp, pose=r.pose) for k, r in enumerate(season)]
        metas_idx = [FrameMeta(id=k, stamp=r.stamp, index=i) for k, (r, i) in enumerate(zip(season, frame_idx))]
        # Poses lie on a 1 m grid of frame indices; the pose rule is strict (d < pos_dist), the
        # frame-offset rule inclusive (|offset| <= 4): 4.5 m is the same boundary on the grid.
        pl = PoseLabeler(pos_dist_m=4.5, pos_yaw_deg=15, neg_dist_m=5.0, neg_yaw_deg=15)
        fl = FrameOffsetLabeler(4, 5)
        sp, si = stack_metas(metas_pose), stack_metas(metas_idx)
        for k in range(30):
            a = pl.label(metas_pose[k], sp)
            b = fl.label(metas_idx[k], si)
            assert np.array_equal(a, b)
    # the same place in both seasons has the same pose
    assert all(np.array_equal(a.pose, b.pose) for a, b in zip(back[:30], back[30:]))


def test_nordland_spacing_and_season_choice(shared_data):
    recs = list(nordland.iter_records(shared_data / "nordland64", seasons=["winter"], limit=3, step=2,
                                      spacing=2.5))
    assert [r.env for r in recs] == ["winter"] * 3
    assert [r.index for r in recs] == [0, 2, 4]
    assert [r.pose[0] for r in recs] == [0.0, 5.0, 10.0]


def test_nordland_bad_layouts(tmp_path, shared_data):
    with pytest.raises(FileNotFoundError, match="Nordland root folder"):
        nordland.iter_records(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no season folders"):
        nordland.iter_records(tmp_path / "empty")
    root = tmp_path / "nl"
    for s in ("summer", "winter"):
        (root / s).mkdir(parents=True)
        for n in (10, 20, 30):
            if s == "winter" and n == 20:
                continue
            shutil.copy(shared_data / "nordland64" / s / f"images-{n:05d}.png", root / s)
    with pytest.raises(FileNotFoundError, match=r"winter/images-00020.png is missing"):
        nordland.iter_records(root)
    with pytest.raises(FileNotFoundError, match="autumn"):
        nordland.iter_records(root, seasons=["autumn"])


# ----------------------------------------------------------------- tartanair


def test_tartanair_axes_depth_and_K(shared_data, tmp_path):
    traj = shared_data / "tartanair_office2_tiny"
    recs = list(tartanair.iter_records(traj))
    assert [r.index for r in recs] == [0, 1]
    lines = (traj / "pose_left.txt").read_text().split("\n")
    ned = np.array([float(v) for v in lines[0].split()])
    r0 = recs[0]
    # Hand-worked: t_enu = (ty, tx, -tz); line 0 is a pure yaw in NED -> pure yaw in ENU,
    # yaw_enu = 90 deg - yaw_ned.
    np.testing.assert_allclose(r0.pose[:3], [ned[1], ned[0], -ned[2]], rtol=0, atol=1e-12)
    yaw_ned = 2 * np.arctan2(ned[5], ned[6])
    yaw_enu = np.pi / 2 - yaw_ned
    R_expect = np.array([[np.cos(yaw_enu), -np.sin(yaw_enu), 0], [np.sin(yaw_enu), np.cos(yaw_enu), 0], [0, 0, 1]])
    np.testing.assert_allclose(quat_to_matrix(r0.pose[3:]), R_expect, atol=1e-9)
    # Optical frame from the ROS pose == airloop_core's NED optical pose, up to the world change A.
    A = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    R_flu_opt = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    for r, line in zip(recs, lines):
        opt_ned = ned_to_camera_pose(line)
        np.testing.assert_allclose(quat_to_matrix(r.pose[3:]) @ R_flu_opt, A @ quat_to_matrix(opt_ned[3:]), atol=1e-9)
    assert np.array_equal(r0.image, rgb(traj / "image_left" / "000000_left.png"))
    assert np.array_equal(recs[1].depth, np.load(traj / "depth_left" / "000001_left_depth.npy"))
    assert np.array_equal(r0.K, [[320, 0, 320], [0, 320, 240], [0, 0, 1]])

    small = list(tartanair.iter_records(traj, resize=(160, 120), env="office2"))
    assert small[0].env == "office2" and small[0].image.shape == (120, 160, 3)
    assert small[0].depth.shape == (120, 160)
    np.testing.assert_allclose(small[0].K, [[80, 0, 79.625], [0, 80, 59.625], [0, 0, 1]])
    # nearest resize keeps real depth samples only
    assert np.isin(small[0].depth, recs[0].depth).all()

    write_bag(tartanair.iter_records(traj), tmp_path / "t")
    back = list(read_frames(tmp_path / "t"))
    for a, b in zip(recs, back):
        assert np.array_equal(a.depth, b.depth) and np.array_equal(a.pose, b.pose)
        assert np.array_equal(a.K, b.K) and np.array_equal(a.image, b.image)


def test_scale_K_pixel_centres():
    # Downscaling by 2: pixel centres 0,1 -> 0.25 ; cx at pixel 1.5 (between 1 and 2) -> 0.5
    K = np.array([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]])
    Ks = scale_K(K, (4, 4), (2, 2))
    np.testing.assert_allclose(Ks, [[5, 0, 0.5], [0, 5, 0.5], [0, 0, 1]])


def test_tartanair_bad_layouts(tmp_path, shared_data):
    src = shared_data / "tartanair_office2_tiny"
    t = tmp_path / "traj"
    shutil.copytree(src, t)
    (t / "pose_left.txt").chmod(0o644)
    (t / "pose_left.txt").write_text(src.joinpath("pose_left.txt").read_text().split("\n")[0] + "\n")
    with pytest.raises(ValueError, match="1 rows but image_left has 2 images"):
        tartanair.iter_records(t)
    (t / "pose_left.txt").write_text("1 2 3 0 0 0 1\n1 2 nan 0 0 0 1\n")
    with pytest.raises(ValueError, match="line 2: NaN"):
        tartanair.iter_records(t)
    (t / "pose_left.txt").unlink()
    with pytest.raises(FileNotFoundError, match="pose_left.txt"):
        tartanair.iter_records(t)
    shutil.copy(src / "pose_left.txt", t / "pose_left.txt")
    (t / "depth_left").chmod(0o755)
    (t / "depth_left" / "000001_left_depth.npy").chmod(0o644)
    (t / "depth_left" / "000001_left_depth.npy").unlink()
    with pytest.raises(FileNotFoundError, match="000001_left_depth.npy"):
        tartanair.iter_records(t)
    assert len(list(tartanair.iter_records(t, depth=False))) == 2


# ----------------------------------------------------------------- folder


def _corridor_folder(shared_data, tmp_path, n=6, names=None):
    d = tmp_path / "imgs"
    d.mkdir()
    src = sorted((shared_data / "corridor" / "ref").glob("*.jpg"))[:n]
    for k, f in enumerate(src):
        shutil.copy(f, d / (names[k] if names else f"frame{k}.jpg"))
    return d, src


def test_folder_match_by_order(shared_data, tmp_path):
    d, src = _corridor_folder(shared_data, tmp_path, n=12)
    # natural order: frame2 < frame10
    rows = [f"{5.0 + 0.5 * k} {k} {2 * k} 0 0 0 0 1" for k in range(12)]
    pf = tmp_path / "poses.txt"
    pf.write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n")
    recs = list(folder.iter_records(d, pf, K=(100, 100, 79.5, 59.5)))
    assert [r.stamp for r in recs] == [5.0 + 0.5 * k for k in range(12)]
    assert [r.pose[:3].tolist() for r in recs] == [[k, 2 * k, 0] for k in range(12)]
    for r, f in zip(recs, src):
        assert np.array_equal(r.image, rgb(f))
    assert recs[0].env == "imgs" and recs[0].K[0, 2] == 79.5


def test_folder_match_by_timestamp_interpolates(shared_data, tmp_path):
    names = ["1000.jpg", "1500.jpg", "2500.jpg", "9000.jpg"]
    d, _ = _corridor_folder(shared_data, tmp_path, n=4, names=names)
    pf = tmp_path / "poses.txt"
    s, c = np.sin(np.pi / 4), np.cos(np.pi / 4)
    pf.write_text(f"1.0 0 0 0 0 0 0 1\n2.0 10 0 0 0 0 {s} {c}\n3.0 10 10 0 0 0 {s} {c}\n")
    st = folder.iter_records(d, pf, match="timestamp", stamp_scale=1e-3)
    recs = list(st)
    assert st.skipped == 1  # 9000 ms is after the last pose
    assert [r.stamp for r in recs] == [1.0, 1.5, 2.5]
    np.testing.assert_allclose(recs[1].pose[:3], [5, 0, 0])
    np.testing.assert_allclose(recs[1].pose[3:], [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)], atol=1e-12)
    np.testing.assert_allclose(recs[2].pose[:3], [10, 5, 0])


def test_folder_bad_inputs(shared_data, tmp_path):
    d, _ = _corridor_folder(shared_data, tmp_path, n=3)
    pf = tmp_path / "p.txt"
    pf.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="2 rows but .* has 3 images"):
        folder.iter_records(d, pf)
    pf.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0\n")
    with pytest.raises(ValueError, match="line 2: expected 8 numbers, got 7"):
        folder.iter_records(d, pf)
    pf.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 0\n2 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="row 2 has a zero quaternion"):
        folder.iter_records(d, pf)
    with pytest.raises(FileNotFoundError, match="missing TUM pose file"):
        folder.iter_records(d, tmp_path / "none.txt")
    (tmp_path / "noimg").mkdir()
    with pytest.raises(FileNotFoundError, match="no images"):
        folder.iter_records(tmp_path / "noimg", pf)
    # mixed image sizes: found while converting, naming both files
    big = np.zeros((50, 70, 3), np.uint8)
    cv2.imwrite(str(d / "frame1.jpg"), big)
    pf.write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match=r"mixed image sizes: .*frame1.jpg is 70x50 but .*frame0.jpg is 160x120"):
        list(folder.iter_records(d, pf))
    (d / "frame2.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(ValueError, match="cannot read image .*frame2.jpg"):
        list(folder.iter_records(d, pf, resize=(160, 120)))


# ----------------------------------------------------------------- multi


def test_multi_orders_parts_and_makes_stamps_monotonic(shared_data, tmp_path):
    nl = shared_data / "nordland64"
    ta = shared_data / "tartanair_office2_tiny"
    existing = tmp_path / "existing"
    write_bag(nordland.iter_records(nl, seasons=["summer"], limit=3, start_stamp=50.0), existing)
    st = multi.iter_records([
        f"nordland {nl} --seasons winter --limit 4 --rate 1",
        ("tartanair", {"path": ta, "env": "office2"}),
        f"bag {existing} --env again",
    ], gap=0.5, resize=(64, 32))
    assert st.total == 9
    out = tmp_path / "m"
    write_bag(st, out)
    back = list(read_frames(out))
    assert [r.env for r in back] == ["winter"] * 4 + ["office2"] * 2 + ["again"] * 3
    stamps = [r.stamp for r in back]
    # part 1 keeps its stamps; each later part starts gap after the previous one's end,
    # keeping its own spacing (tartanair 10 Hz, existing bag 10 Hz)
    np.testing.assert_allclose(stamps, [1, 2, 3, 4, 4.5, 4.6, 5.1, 5.2, 5.3], atol=1e-9)
    assert all(r.image.shape == (32, 64, 3) for r in back)
    # tartanair K scaled 640x480 -> 64x32
    np.testing.assert_allclose(back[4].K, scale_K(tartanair.K_640x480, (640, 480), (64, 32)))
    assert back[4].depth.shape == (32, 64)


def test_multi_bad_specs(shared_data, tmp_path):
    with pytest.raises(ValueError, match="unknown spec kind 'kitti'"):
        multi.iter_records(["kitti /x"])
    with pytest.raises(ValueError, match="unrecognized arguments: --bogus"):
        multi.iter_records([f"nordland {shared_data / 'nordland64'} --bogus 3"])
    with pytest.raises(ValueError, match="the following arguments are required"):
        multi.iter_records(["tartanair"])
    with pytest.raises(FileNotFoundError, match="bag not found"):
        multi.iter_records([f"bag {tmp_path / 'nobag'}"])
