"""RobotCar converter on a tiny fake run: real corridor images + a hand-made INS csv."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from airloop_core.geometry import quat_to_matrix, wrap_angle_deg, yaw_from_quat
from bags_tools.converters import robotcar
from bags_tools.converters.common import load_image
from bags_tools.frames import read_frames, write_bag

HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
          "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")


def ins_row(t_us, northing, easting, down, roll, pitch, yaw):
    return f"{t_us},INS_SOLUTION_GOOD,51.7,-1.2,110.0,{northing},{easting},{down},30U,0,0,0,{roll},{pitch},{yaw}"


def make_run(shared_data, tmp_path, image_us, rows):
    run = tmp_path / "2014-12-09-13-21-02"
    (run / "stereo" / "centre").mkdir(parents=True)
    (run / "gps").mkdir()
    src = sorted((shared_data / "corridor" / "query").glob("*.jpg"))
    for k, t in enumerate(image_us):
        shutil.copy(src[k], run / "stereo" / "centre" / f"{t}.jpg")
    (run / "gps" / "ins.csv").write_text(HEADER + "\n" + "\n".join(rows) + "\n")
    return run, src


def test_ins_interpolated_to_image_times_with_wrapped_yaw(shared_data, tmp_path):
    d179, dm179 = np.radians(179.0), np.radians(-179.0)
    rows = [
        ins_row(1_000_000, 5_735_000.0, 620_000.0, -110.0, 0, 0, d179),
        ins_row(1_100_000, 5_735_010.0, 620_020.0, -112.0, 0, 0, dm179),
        ins_row(1_200_000, 5_735_020.0, 620_020.0, -112.0, 0, 0, 0.0),
    ]
    # image 1: midway between rows 1-2; image 2: 1/4 between rows 2-3; image 0: before the INS
    run, src = make_run(shared_data, tmp_path, [900_000, 1_050_000, 1_125_000], rows)
    st = robotcar.iter_records(run, images="stereo/centre")
    recs = list(st)
    assert st.skipped == 1
    assert [r.stamp for r in recs] == [1.05, 1.125]
    assert recs[0].env == "2014-12-09-13-21-02"
    # ENU: x = easting, y = northing, z = -down
    np.testing.assert_allclose(recs[0].pose[:3], [620_010.0, 5_735_005.0, 111.0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(recs[1].pose[:3], [620_020.0, 5_735_012.5, 112.0], rtol=0, atol=1e-6)
    # INS yaw midway between 179 and -179 is 180 (not 0): ENU yaw = 90 - 180 = -90 deg.
    yaw0 = np.degrees(yaw_from_quat(recs[0].pose[3:]))
    assert abs(wrap_angle_deg(yaw0 + 90.0)) < 1e-6
    assert recs[0].extra["yaw_deg"] == pytest.approx(-90.0, abs=1e-6)
    # 1/4 of the way from -179 to 0 (short arc): -134.25 INS -> 224.25 ENU -> wrapped -135.75
    assert recs[1].extra["yaw_deg"] == pytest.approx(-135.75, abs=1e-6)
    assert -180.0 <= recs[1].extra["yaw_deg"] < 180.0
    assert np.array_equal(recs[0].image, load_image(src[1]))

    out = tmp_path / "bag"
    write_bag(robotcar.iter_records(run), out)
    back = list(read_frames(out))
    assert [b.stamp for b in back] == [1.05, 1.125]
    assert all(np.array_equal(a.pose, b.pose) and np.array_equal(a.image, b.image) for a, b in zip(recs, back))


def test_roll_pitch_and_heading_axes(tmp_path):
    f = tmp_path / "ins.csv"
    f.write_text(HEADER + "\n" + ins_row(0, 0, 0, 0, 0, 0, np.pi / 2) + "\n"
                 + ins_row(1, 1, 2, 3, 0.1, -0.2, np.pi / 2) + "\n")
    _, p = robotcar.read_ins(f)
    # Heading due east in NED (yaw = 90 deg) is ENU yaw 0: body x (forward) along +x (east).
    R = quat_to_matrix(p[0, 3:])
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(p[1, :3], [2, 1, -3])
    # Body x in NED is Rz Ry e_x = (.., .., -sin(pitch)) down, i.e. +sin(pitch) up in ENU;
    # roll does not move the forward axis.
    R1 = quat_to_matrix(p[1, 3:])
    np.testing.assert_allclose(R1[:, 0], [np.cos(-0.2), 0.0, np.sin(-0.2)], atol=1e-12)
    # FLU left of an east-facing car is north (+y); positive roll (right side down) lifts it:
    # by hand, left = (-sin r sin p, cos r, sin r cos p) in ENU.
    r, pt = 0.1, -0.2
    np.testing.assert_allclose(R1[:, 1], [-np.sin(r) * np.sin(pt), np.cos(r), np.sin(r) * np.cos(pt)], atol=1e-12)


def test_bayer_demosaic_recovers_colour(tmp_path):
    # A flat colour mosaiced with the GBRG pattern must demosaic back to that colour.
    r, g, b = 200, 120, 40
    h, w = 16, 20
    mosaic = np.zeros((h, w), np.uint8)
    mosaic[0::2, 0::2] = g
    mosaic[0::2, 1::2] = b
    mosaic[1::2, 0::2] = r
    mosaic[1::2, 1::2] = g
    f = tmp_path / "m.png"
    cv2.imwrite(str(f), mosaic)
    img = load_image(f, demosaic="gbrg")
    assert img.shape == (h, w, 3)
    np.testing.assert_allclose(img[4:-4, 4:-4].reshape(-1, 3).mean(0), [r, g, b], atol=2)
    grey = load_image(f)
    assert grey.shape == (h, w, 3) and np.array_equal(grey[..., 0], mosaic)


@pytest.mark.parametrize(
    "rows, header, message",
    [
        ([ins_row(1, 0, 0, 0, 0, 0, 0)], HEADER, "1 data rows, need at least 2"),
        ([ins_row(1, 0, 0, 0, 0, 0, 0), ins_row(2, "nan", 0, 0, 0, 0, 0)], HEADER, "line 3: NaN"),
        ([ins_row(2, 0, 0, 0, 0, 0, 0), ins_row(1, 0, 0, 0, 0, 0, 0)], HEADER, "line 3: timestamp does not increase"),
        ([ins_row(1, 0, 0, 0, 0, 0, 0), "2,x"], HEADER, "line 3: missing or non-numeric"),
        ([], HEADER.replace("yaw", "heading"), r"lacks column\(s\) \['yaw'\]"),
    ],
)
def test_bad_ins(tmp_path, rows, header, message):
    f = tmp_path / "ins.csv"
    f.write_text(header + "\n" + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=message):
        robotcar.read_ins(f)


def test_missing_files_are_named(shared_data, tmp_path):
    rows = [ins_row(1_000_000, 0, 0, 0, 0, 0, 0), ins_row(2_000_000, 1, 0, 0, 0, 0, 0)]
    run, _ = make_run(shared_data, tmp_path, [1_500_000], rows)
    with pytest.raises(FileNotFoundError, match="mono_left"):
        robotcar.iter_records(run, images="mono_left")
    (run / "gps" / "ins.csv").unlink()
    with pytest.raises(FileNotFoundError, match=r"missing RobotCar INS csv: .*gps/ins.csv"):
        robotcar.iter_records(run)
    (run / "gps" / "ins.csv").write_text(HEADER + "\n" + "\n".join(
        [ins_row(5_000_000, 0, 0, 0, 0, 0, 0), ins_row(6_000_000, 1, 0, 0, 0, 0, 0)]) + "\n")
    with pytest.raises(ValueError, match="inside the INS time span"):
        robotcar.iter_records(run)
