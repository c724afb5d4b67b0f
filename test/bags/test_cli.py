"""``python -m bags_tools`` end to end: conversions, and bad input -> one error line, no output."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from bags_tools import cli
from bags_tools.frames import read_frames

REPO = Path(__file__).resolve().parents[2]


def run(*args, cwd=REPO):
    p = subprocess.run([sys.executable, "-m", "bags_tools", *map(str, args)], cwd=cwd,
                       capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout, p.stderr


def check_failure(result, out: Path, match: str):
    rc, stdout, stderr = result
    assert rc != 0, stdout
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("airloop-bags") and "error" in lines[0]
    assert "Traceback" not in stderr
    assert match in lines[0], lines[0]
    assert not out.exists()
    # and no temporary sibling left behind
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.partial")]
    return lines[0]


def test_convert_then_inspect(shared_data, tmp_path):
    out = tmp_path / "n"
    rc, stdout, stderr = run("convert", "nordland", shared_data / "nordland64", out, "--limit", 4,
                             "--seasons", "winter,summer", "--quiet")
    assert rc == 0, stderr
    assert stdout.strip() == (f"wrote {out}: 26 messages (/airloop/environment 2, /camera/image_raw 8, "
                              "/odom 8, /ground_truth/pose 8)")
    assert stderr == ""  # no tty -> no progress bar
    assert [r.env for r in read_frames(out)] == ["winter"] * 4 + ["summer"] * 4
    rc, stdout, _ = run("inspect", out, "--json")
    assert rc == 0
    info = json.loads(stdout)
    assert [e["name"] for e in info["environments"]] == ["winter", "summer"]
    assert info["environments"][1]["start"] == pytest.approx(1.4)
    # existing output: refused, left intact; --overwrite replaces it
    before = sorted(p.name for p in out.iterdir())
    rc, _, stderr = run("convert", "nordland", shared_data / "nordland64", out, "--limit", 2)
    assert rc == 1 and len(stderr.strip().splitlines()) == 1 and "already exists" in stderr
    assert "--overwrite" in stderr
    assert sorted(p.name for p in out.iterdir()) == before and len(list(read_frames(out))) == 8
    rc, _, stderr = run("convert", "nordland", shared_data / "nordland64", out, "--limit", 2, "--overwrite")
    assert rc == 0, stderr
    assert len(list(read_frames(out))) == 4


def test_ros1_and_tartanair_via_cli(shared_data, tmp_path):
    rc, stdout, stderr = run("convert", "ros1", shared_data / "t265" / "trimmed_locoffice.bag", tmp_path / "t")
    assert rc == 0, stderr
    assert "/camera/fisheye1/image_raw 3" in stdout and "/camera/odom/sample 19" in stdout
    rc, stdout, stderr = run("convert", "tartanair", shared_data / "tartanair_office2_tiny", tmp_path / "ta",
                             "--resize", "160x120", "--compressed", "png")
    assert rc == 0, stderr
    assert "/camera/image_raw/compressed 2" in stdout and "/camera/depth/image_raw 2" in stdout


def _folder_case(shared_data, root: Path, pose_text: str | None, bad_image: bytes | None = None,
                 big_image: bool = False):
    """An image folder (3 corridor frames) + pose file made for one bad-input case."""
    import cv2

    imgs = root / "imgs"
    imgs.mkdir(parents=True)
    for k, f in enumerate(sorted((shared_data / "corridor" / "ref").glob("*.jpg"))[:3]):
        shutil.copy(f, imgs / f"{k}.jpg")
    if big_image:
        cv2.imwrite(str(imgs / "2.jpg"), np.zeros((60, 80, 3), np.uint8))
    if bad_image is not None:
        (imgs / "1.jpg").write_bytes(bad_image)
    poses = root / "poses.txt"
    if pose_text is not None:
        poses.write_text(pose_text)
    return imgs, poses


def test_bad_inputs_fail_with_one_line(shared_data, tmp_path):
    good_rows = "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n"
    cases = []

    def add(name, make_args, match):
        root = tmp_path / name
        root.mkdir()
        out = root / "out"
        cases.append((make_args(root, out), out, match))

    add("noroot", lambda r, o: ["convert", "nordland", r / "nope", o], "Nordland root folder")
    add("nopose", lambda r, o: ["convert", "folder", *_folder_case(shared_data, r, None), o],
        "missing TUM pose file")
    add("fewrows", lambda r, o: ["convert", "folder", *_folder_case(shared_data, r, good_rows[:32]), o],
        "2 rows but")
    add("nan", lambda r, o: ["convert", "folder",
                             *_folder_case(shared_data, r, good_rows.replace("1 0 0 0 0", "1 0 0 nan 0")), o],
        "line 2: NaN")
    add("mixed", lambda r, o: ["convert", "folder", *_folder_case(shared_data, r, good_rows, big_image=True), o],
        "mixed image sizes")
    add("garbage", lambda r, o: ["convert", "folder", *_folder_case(shared_data, r, good_rows, b"garbage"), o,
                                 "--resize", "64x48"], "cannot read image")

    def tartan_without_poses(r, o):
        ta = r / "ta"
        shutil.copytree(shared_data / "tartanair_office2_tiny", ta)
        (ta / "pose_left.txt").chmod(0o644)
        (ta / "pose_left.txt").unlink()
        return ["convert", "tartanair", ta, o]

    add("tartan", tartan_without_poses, "pose_left.txt")

    def fake_ros1(r, o):
        (r / "fake.bag").write_bytes(b"hello")
        return ["convert", "ros1", r / "fake.bag", o]

    add("ros1", fake_ros1, "cannot read ROS 1 bag")
    add("multi", lambda r, o: ["convert", "multi", o, "nordland"], "required")
    add("usage", lambda r, o: ["convert", "nordland"], "required: root, out")
    # Independent processes: run them side by side.
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(lambda c: run(*c[0]), cases))
    for (args, out, match), result in zip(cases, results):
        check_failure(result, out, match)


def test_inspect_damaged_bags(shared_data, tmp_path):
    good = tmp_path / "g"
    rc, _, stderr = run("convert", "nordland", shared_data / "nordland64", good, "--limit", 5)
    assert rc == 0, stderr
    trunc = tmp_path / "trunc"
    shutil.copytree(good, trunc)
    data = (good / "g.mcap").read_bytes()
    (trunc / "g.mcap").write_bytes(data[: len(data) // 3])
    for bag, match in ((trunc, "corrupt or truncated"), (tmp_path / "missing", "bag not found"),
                       (shared_data / "corridor", "no metadata.yaml")):
        rc, stdout, stderr = run("inspect", bag)
        assert rc == 1 and stdout == ""
        assert len(stderr.strip().splitlines()) == 1 and match in stderr and "Traceback" not in stderr


def test_optional_subcommands_are_guarded(monkeypatch, capsys, tmp_path):
    # A missing optional module is simply absent; a broken one reports itself only when used.
    broken = tmp_path / "airloop_broken_helper.py"
    broken.write_text("raise RuntimeError('half-written module')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli, "_OPTIONAL", (("synth", "bags_tools.no_such_module", "add_parser"),
                                           ("play", "airloop_broken_helper", "add_parser")))
    assert cli.main(["inspect", str(tmp_path / "nothing")]) == 1
    assert "bag not found" in capsys.readouterr().err
    assert cli.main(["play", "x"]) == 1
    err = capsys.readouterr().err
    assert "play is unavailable" in err and "half-written module" in err
    assert cli.main(["synth"]) == 2  # not registered at all


def test_progress_bar_only_on_a_tty(monkeypatch):
    import io

    from bags_tools import progress as prog

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    assert list(prog.progress(range(5), total=5, desc="frames")) == list(range(5))
    assert "frames:" in tty.getvalue() and "/5" in tty.getvalue()  # a bar was drawn
    tty2 = Tty()
    monkeypatch.setattr(sys, "stderr", tty2)
    assert list(prog.progress(range(3), quiet=True)) == [0, 1, 2]
    assert tty2.getvalue() == ""
    pipe = io.StringIO()  # not a tty
    monkeypatch.setattr(sys, "stderr", pipe)
    assert list(prog.progress(range(3))) == [0, 1, 2]
    assert pipe.getvalue() == ""
    assert prog.summary_line("b", {"/a": 2, "/b": 3}) == "wrote b: 5 messages (/a 2, /b 3)"
