"""The procedural world: determinism, ground truth, revisits, appearance, geometry, CLI."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from airloop_core.geometry import wrap_angle_deg, wrap_angle_rad
from bags_tools.synth import world
from bags_tools.synth.mounting import BASE_FRAME, CAMERA_FRAME, MOUNT, OPTICAL_FRAME
from bags_tools.synth.render import SKY_DEPTH, intrinsics
from bags_tools.synth.trajectory import Leg, Road, ellipse_road, keyframes, leg_points, route_path

SMALL = (60, 80)


@pytest.fixture(scope="module")
def all_envs():
    """8 frames of every environment at 60x80 (one generation shared by the tests)."""
    recs = list(world.generate(1, None, frames_per_env=8, size=SMALL))
    return {name: [r for r in recs if r.env == name] for name in world.DEFAULT_ENVIRONMENTS}, recs


def _key(recs):
    return [(r.stamp, r.env, r.index, r.image.tobytes(), r.depth.tobytes(), r.pose.tobytes()) for r in recs]


def test_same_seed_gives_identical_bytes_other_seed_differs():
    envs = ["meadow_summer", "city"]
    a = list(world.generate(5, envs, frames_per_env=5, size=(32, 48)))
    b = list(world.generate(5, envs, frames_per_env=5, size=(32, 48)))
    assert _key(a) == _key(b)
    c = list(world.generate(6, envs, frames_per_env=5, size=(32, 48)))
    assert all(x.image.tobytes() != y.image.tobytes() for x, y in zip(a, c))
    assert not np.allclose(np.stack([r.pose for r in a]), np.stack([r.pose for r in c]))
    # An environment's frames do not depend on which others are generated with it.
    alone = list(world.generate(5, ["city"], frames_per_env=5, size=(32, 48)))
    assert [r.image.tobytes() for r in alone] == [r.image.tobytes() for r in a if r.env == "city"]
    assert [r.depth.tobytes() for r in alone] == [r.depth.tobytes() for r in a if r.env == "city"]


def test_records_carry_consistent_ground_truth(all_envs):
    by_env, recs = all_envs
    assert [r.env for r in recs] == [n for n in world.DEFAULT_ENVIRONMENTS for _ in range(8)]
    stamps = np.array([r.stamp for r in recs])
    np.testing.assert_allclose(stamps, world.DEFAULT_START_STAMP + np.arange(len(recs)) / world.DEFAULT_RATE_HZ)
    K = np.array([[40.0, 0, 39.5], [0, 40.0, 29.5], [0, 0, 1]])  # 90 deg hfov at 80 px: fx = 80/2
    for name, rs in by_env.items():
        assert [r.index for r in rs] == list(range(8))
        for r in rs:
            assert r.image.shape == (60, 80, 3) and r.image.dtype == np.uint8
            assert r.depth.shape == (60, 80) and r.depth.dtype == np.float32
            assert np.all(r.depth > 0) and np.all(r.depth <= SKY_DEPTH)
            np.testing.assert_allclose(r.K, K)
            assert r.pose.shape == (7,) and r.pose[3] == 0 and r.pose[4] == 0  # level base
            assert abs(np.linalg.norm(r.pose[3:]) - 1) < 1e-12
            # the pose is base_link's, on the ground; the camera rides MOUNT.z above it
            assert abs(r.pose[2]) <= 0.05 + 1e-12 and r.extra["place"] == world.ENVIRONMENTS[name].place
            assert 1.0 < r.pose[2] + MOUNT.z < 1.4
            assert r.frame_id == OPTICAL_FRAME and r.extra["body_frame"] == BASE_FRAME
            assert ("tf_static" in r.extra) == (r.index == 0)
    np.testing.assert_allclose(intrinsics((120, 160)), [[80, 0, 79.5], [0, 80, 59.5], [0, 0, 1]])


ADVERSE = [n for n in world.ENVIRONMENTS if n not in world.DEFAULT_ENVIRONMENTS]


def test_adverse_environments_are_named_only_and_drive_an_existing_route():
    assert world.DEFAULT_ENVIRONMENTS == ("meadow_summer", "meadow_winter", "meadow_night", "meadow_fog",
                                          "city", "forest")
    assert world.resolve_environments(None) == list(world.DEFAULT_ENVIRONMENTS)
    assert set(ADVERSE) == {"meadow_dense_fog", "city_night", "city_fog", "forest_night", "forest_fog"}
    for name in ADVERSE:
        spec = world.ENVIRONMENTS[name]
        day = [e for e in world.DEFAULT_ENVIRONMENTS
               if world.ENVIRONMENTS[e].place == spec.place and world.ENVIRONMENTS[e].route == spec.route]
        assert day, f"{name} drives a route no default environment of {spec.place} drives (its layout would change)"
        xyz, _, _ = world.route_poses(3, name, 200)
        ref, _, _ = world.route_poses(3, day[0], 200)
        np.testing.assert_allclose(xyz[:, :2], ref[:, :2], atol=0.5)  # the same path; only the sway differs


@pytest.mark.parametrize("name", ADVERSE)
def test_adverse_environments_are_dark_or_foggy(name):
    spec = world.ENVIRONMENTS[name]
    day_name = "meadow_summer" if spec.place == "meadow" else spec.place
    env, day = world.SynthEnvironment(1, name, 8, SMALL), world.SynthEnvironment(1, day_name, 8, SMALL)
    img, depth = zip(*(env.render(i) for i in range(8)))
    img, depth = np.stack(img), np.stack(depth)
    day_img = np.stack([day.render(i)[0] for i in range(8)])
    if spec.condition.light == "night":
        # lit windows keep a night city brighter than a night meadow
        assert _grey(img).mean() < 0.7 * _grey(day_img).mean()
    else:
        fog_rgb = np.array(spec.condition.fog_rgb) * 255
        assert np.abs(img[depth > 10] - fog_rgb).mean() < 10 < np.abs(day_img[depth > 10] - fog_rgb).mean()


@pytest.mark.parametrize("name", world.DEFAULT_ENVIRONMENTS)
def test_every_environment_revisits_places(name):
    n = 400
    xyz, yaw, poses = world.route_poses(2, name, n)
    d = np.linalg.norm(xyz[:, None, :2] - xyz[None, :, :2], axis=-1)
    dyaw = np.abs(wrap_angle_deg(np.rad2deg(yaw[:, None] - yaw[None, :])))
    far_in_time = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :]) > n // 8
    same_view = (d < 2.0) & (dyaw < 30) & far_in_time
    assert same_view.any(1).mean() > 0.25, "too few queries with a same-heading revisit"
    other_heading = (d < 2.0) & (dyaw > 60) & far_in_time
    assert other_heading.any(1).mean() > 0.1, "no revisits from other headings"
    # quaternion = pure yaw
    np.testing.assert_allclose(2 * np.arctan2(poses[:, 5], poses[:, 6]), yaw, atol=1e-12)


@pytest.mark.parametrize("place_name", ["meadow", "city", "forest"])
def test_cameras_keep_clear_of_blocks(place_name):
    place = world.build_place_for(3, place_name)
    iy, ix = np.nonzero(place.occ)
    for name, spec in world.ENVIRONMENTS.items():
        if spec.place != place_name:
            continue
        xyz, yaw, _ = world.route_poses(3, name, 300, place)
        cam, _, _ = MOUNT.camera_poses(xyz, yaw)
        # distance from each base and each camera to each block's square [ix, ix+1] x [iy, iy+1]; the
        # camera is as far off the route as its mount reaches
        for at, margin in ((xyz, 0.0), (cam, np.hypot(MOUNT.x, MOUNT.y))):
            gx = np.maximum(np.maximum(ix[None] - at[:, :1], at[:, :1] - ix[None] - 1), 0)
            gy = np.maximum(np.maximum(iy[None] - at[:, 1:2], at[:, 1:2] - iy[None] - 1), 0)
            assert np.hypot(gx, gy).min() > place.spec.clearance - margin - 0.2, name


def test_meadow_environments_share_one_layout():
    a = world.build_place_for(4, "meadow")
    b = world.build_place_for(4, "meadow")
    assert np.array_equal(a.occ, b.occ) and np.array_equal(a.height, b.height)
    assert not np.array_equal(a.occ, world.build_place_for(5, "meadow").occ)
    summer = world.SynthEnvironment(4, "meadow_summer", 30, SMALL, place=a)
    fog = world.SynthEnvironment(4, "meadow_fog", 30, SMALL, place=a)
    x, y, z = summer.camera_xyz[7]
    idx_s, depth_s = summer.caster.render(x, y, z, summer.camera_yaw[7])
    idx_f, depth_f = fog.caster.render(x, y, z, summer.camera_yaw[7])
    np.testing.assert_array_equal(depth_s, depth_f)  # same terrain seen from the same pose ...
    img_s, img_f = summer.appearance.finish(idx_s, depth_s), fog.appearance.finish(idx_f, depth_f)
    assert np.abs(img_s.astype(int) - img_f.astype(int)).mean() > 20  # ... looks different


def _grey(img):
    return img.astype(np.float64).mean(-1)


def _saturation(img):
    f = img.astype(np.float64)
    mx, mn = f.max(-1), f.min(-1)
    return np.where(mx > 0, (mx - mn) / np.maximum(mx, 1), 0).mean()


def test_environments_differ_in_appearance(all_envs):
    by_env, _ = all_envs
    imgs = {n: np.stack([r.image for r in rs]) for n, rs in by_env.items()}
    depth = {n: np.stack([r.depth for r in rs]) for n, rs in by_env.items()}
    bright = {n: _grey(v).mean() for n, v in imgs.items()}
    sat = {n: np.mean([_saturation(i) for i in v]) for n, v in imgs.items()}
    assert bright["meadow_night"] < 0.4 * bright["meadow_summer"]
    assert bright["meadow_winter"] > 1.2 * bright["meadow_summer"]
    assert sat["meadow_winter"] < 0.5 * sat["meadow_summer"]
    # Fog is depth dependent: far pixels fade to the fog colour, near ones keep theirs.
    fog_rgb = np.array(world.ENVIRONMENTS["meadow_fog"].condition.fog_rgb) * 255
    far_fog = np.abs(imgs["meadow_fog"][depth["meadow_fog"] > 20] - fog_rgb).mean()
    near_fog = np.abs(imgs["meadow_fog"][depth["meadow_fog"] < 2.5] - fog_rgb).mean()
    far_sun = np.abs(imgs["meadow_summer"][depth["meadow_summer"] > 20] - fog_rgb).mean()
    assert far_fog < 12 < 30 < far_sun and near_fog > 3 * far_fog
    # Every pair of environments differs in its mean colour.
    means = {n: v.reshape(-1, 3).mean(0) for n, v in imgs.items()}
    for a, b in itertools.combinations(means, 2):
        assert np.linalg.norm(means[a] - means[b]) > 15, (a, b, means[a], means[b])


def _quat_matrix(q):
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# optical (x right, y down, z forward) -> body (x forward, y left, z up)
OPT_TO_BODY = np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])


def _backproject(depth, K, pose):
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    p_opt = rays * depth[..., None]
    return (p_opt @ OPT_TO_BODY.T) @ _quat_matrix(pose[3:]).T + pose[:3]


def _project(points, K, pose):
    body = (points - pose[:3]) @ _quat_matrix(pose[3:])
    opt = body @ OPT_TO_BODY  # inverse of a rotation = transpose
    return K[0, 0] * opt[..., 0] / opt[..., 2] + K[0, 2], K[1, 1] * opt[..., 1] / opt[..., 2] + K[1, 2], opt[..., 2]


def test_depth_is_consistent_with_K_pose_and_the_world():
    env = world.SynthEnvironment(7, "city", 500, SMALL)
    place = env.place
    S = place.size
    for i in (40, 250):
        img, depth = env.render(i)
        P = _backproject(depth.astype(np.float64), env.K, env.camera_poses[i])
        seen = depth < SKY_DEPTH
        ground = seen & (np.abs(P[..., 2]) < 1e-3)
        wall = seen & ~ground
        assert ground.sum() > 500 and wall.sum() > 500
        gx, gy = np.floor(P[..., 0]).astype(int), np.floor(P[..., 1]).astype(int)
        assert (~place.occ[gy[ground], gx[ground]]).mean() > 0.99  # ground is seen in free cells
        # Wall points lie on a grid line, against a block at least that tall.
        x, y, z = P[..., 0][wall], P[..., 1][wall], P[..., 2][wall]
        assert z.min() > -1e-3

        def block(ix, iy):
            ok = (ix >= 0) & (ix < S) & (iy >= 0) & (iy < S)
            ix, iy = np.clip(ix, 0, S - 1), np.clip(iy, 0, S - 1)
            return ok & place.occ[iy, ix] & (place.height[iy, ix] >= z - 1e-3)

        rx, ry = np.round(x).astype(int), np.round(y).astype(int)
        fx, fy = np.floor(x).astype(int), np.floor(y).astype(int)
        on_x = (np.abs(x - rx) < 2e-3) & (block(rx, fy) | block(rx - 1, fy))
        on_y = (np.abs(y - ry) < 2e-3) & (block(fx, ry) | block(fx, ry - 1))
        assert (on_x | on_y).mean() > 0.995
        # The next frame sees the same points where its pose says they are, with the same colour.
        img2, depth2 = env.render(i + 1)
        u, v, zc = _project(P, env.K, env.camera_poses[i + 1])
        ui, vi = np.round(u).astype(int), np.round(v).astype(int)
        inb = seen & (zc > 0.1) & (ui >= 0) & (ui < SMALL[1]) & (vi >= 0) & (vi < SMALL[0])
        assert inb.sum() > 300
        d2 = depth2[np.clip(vi, 0, SMALL[0] - 1), np.clip(ui, 0, SMALL[1] - 1)]
        agree = inb & (np.abs(d2 - zc) < 0.05 * zc)
        assert agree.sum() > 0.9 * inb.sum()
        c2 = img2[np.clip(vi, 0, SMALL[0] - 1), np.clip(ui, 0, SMALL[1] - 1)].astype(int)
        diff = np.abs(c2 - img.astype(int)).mean(-1)[agree].mean()
        unrelated = np.abs(img2.astype(int) - img[::-1, ::-1].astype(int)).mean()
        assert diff < 0.4 * unrelated


def test_keyframes_turn_on_the_spot_then_drive():
    xy, yaw, prog = keyframes(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]))
    np.testing.assert_allclose(xy, [[0, 0], [1, 0], [1, 0], [1, 1]])
    np.testing.assert_allclose(yaw, [0, 0, np.pi / 2, np.pi / 2])
    np.testing.assert_allclose(prog, [0, 1, 1 + np.pi / 2, 2 + np.pi / 2])
    # There and back: a U-turn of pi on the spot.
    xy, yaw, prog = keyframes(np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(yaw, [0, 0, np.pi, np.pi])
    np.testing.assert_allclose(prog, [0, 2, 2 + np.pi, 4 + np.pi])


def test_legs_follow_direction_phase_and_offset():
    circle = ellipse_road("c", (10.0, 10.0), 5.0, 5.0)  # counter-clockwise
    ccw = leg_points(circle, Leg("c", 1, 0.25, 1.0, offset=0.5))  # left of CCW travel = inside
    cw = leg_points(circle, Leg("c", -1, 0.0, 0.5, offset=0.5))  # left of CW travel = outside
    np.testing.assert_allclose(np.hypot(*(ccw - 10).T), 4.5, atol=1e-3)
    np.testing.assert_allclose(np.hypot(*(cw - 10).T), 5.5, atol=1e-3)
    np.testing.assert_allclose(ccw[0], [10 - 0.0, 10 + 4.5], atol=0.05)  # phase 1/4: top of the circle
    assert np.allclose(ccw[0], ccw[-1], atol=0.01)  # a full lap comes back
    a, b = cw[1] - cw[0], cw[2] - cw[1]
    assert a[0] * b[1] - a[1] * b[0] < 0  # clockwise
    lane = Road("l", np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]), False)
    path = route_path({"l": lane}, [Leg("l", 1), Leg("l", -1)])
    np.testing.assert_allclose(path[[0, 2, -1], 0], [0, 2, 0])
    with pytest.raises(KeyError, match="nope"):
        route_path({"l": lane}, [Leg("nope")])


def test_bad_arguments_are_named():
    with pytest.raises(KeyError, match="atlantis"):
        next(world.generate(0, ["atlantis"]))
    with pytest.raises(ValueError, match="frames_per_env"):
        next(world.generate(0, ["city"], frames_per_env=1))
    with pytest.raises(ValueError, match="size"):
        next(world.generate(0, ["city"], size=(4, 4)))
    with pytest.raises(ValueError, match="rate_hz"):
        next(world.generate(0, ["city"], rate_hz=0))
    with pytest.raises(ValueError, match="seed"):
        next(world.generate(-1, ["city"]))
    with pytest.raises(ValueError, match="twice"):
        next(world.generate(0, ["city", "city"]))
    env = world.SynthEnvironment(0, "city", 4, SMALL)
    iy, ix = np.argwhere(env.place.occ)[len(np.argwhere(env.place.occ)) // 2]
    with pytest.raises(ValueError, match="outside the free space"):
        env.caster.render(ix + 0.5, iy + 0.5, 1.2, 0.0)


def test_cli_writes_a_bag_that_reads_back(tmp_path, capsys):
    bag_frames = pytest.importorskip("bags_tools.frames")
    from bags_tools import cli

    out = tmp_path / "synth_bag"
    args = ["synth", str(out), "--seed", "3", "--envs", "meadow_night,forest", "--frames-per-env", "4",
            "--size", "32x48", "--rate", "20"]
    assert cli.main(args) == 0
    back = list(bag_frames.read_frames(out))
    ref = list(world.generate(3, ["meadow_night", "forest"], 4, (32, 48), 20.0))
    assert [r.env for r in back] == [r.env for r in ref]
    assert [r.index for r in back] == [r.index for r in ref]
    for a, b in zip(back, ref):
        assert abs(a.stamp - b.stamp) < 1e-6
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)
        np.testing.assert_allclose(a.K, b.K)
    assert cli.main(args) == 1  # exists, no --overwrite
    assert "exist" in capsys.readouterr().err
    assert cli.main(["synth", str(tmp_path / "x"), "--size", "big"]) == 2
    assert "HEIGHTxWIDTH" in capsys.readouterr().err


# ---------------------------------------------------------------- drifting odometry


def _yaw(q):
    return 2 * np.arctan2(q[..., 2], q[..., 3])


def test_default_odometry_drifts_by_metres_and_degrees_while_ground_truth_stays_exact():
    from airloop_core.metrics.ate import ate

    ates, yaw_err = [], []
    for name in world.DEFAULT_ENVIRONMENTS:
        gt, track = world.route_odometry(0, name, world.DEFAULT_FRAMES_PER_ENV)
        _, _, exact = world.route_poses(0, name, world.DEFAULT_FRAMES_PER_ENV)
        np.testing.assert_array_equal(gt, exact)
        np.testing.assert_array_equal(track.poses[0], gt[0])  # odometry starts at the environment's pose
        ates.append(ate(track.poses, gt).rmse)
        d = np.rad2deg(_yaw(track.poses[-1, 3:]) - _yaw(gt[-1, 3:]))
        yaw_err.append(abs(wrap_angle_deg(d)))
    assert np.median(ates) >= 1.0, ates
    assert min(ates) > 0.1, ates
    assert max(yaw_err) >= 2.0, yaw_err


def test_zero_noise_gives_perfect_odometry_and_no_covariance():
    from airloop_core.metrics.ate import ate

    gt, track = world.route_odometry(0, "city", 200, noise=0.0)
    np.testing.assert_array_equal(track.poses, gt)
    assert ate(track.poses, gt, align=False).rmse == 0.0
    assert ate(track.poses, gt).rmse < 1e-9  # the alignment's SVD leaves rounding only
    assert not track.pose_covariance.any()


def test_odometry_is_reproducible_per_seed_and_independent_of_other_environments():
    a = world.route_odometry(4, "forest", 300)[1].poses
    b = world.route_odometry(4, "forest", 300)[1].poses
    c = world.route_odometry(5, "forest", 300)[1].poses
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.1
    # The bag's records carry the same odometry as route_odometry, whose draws depend on
    # the seed and the environment's name only.
    recs = list(world.generate(2, ["city"], 5, SMALL))
    _, track = world.route_odometry(2, "city", 5)
    np.testing.assert_array_equal(np.array([r.extra["odom_pose"] for r in recs]), track.poses)
    np.testing.assert_array_equal(recs[-1].extra["odom_pose_covariance"], track.pose_covariance[-1])


def test_covariance_grows_and_matches_the_spread_of_the_random_part():
    from bags_tools.synth.odometry import OdometryDrift, drift_odometry

    xyz, yaw, _ = world.route_poses(0, "meadow_summer", 150)
    model = OdometryDrift(scale_bias=0.0, yaw_bias_per_m=0.0)  # the covariance models the random part only
    ends = []
    for s in range(300):
        tr = drift_odometry(xyz, yaw, 0.1, model, np.random.default_rng(s))
        dyaw = _yaw(tr.poses[-1, 3:]) - yaw[-1]
        ends.append([tr.poses[-1, 0], tr.poses[-1, 1], wrap_angle_rad(dyaw)])
    cov = tr.pose_covariance
    assert not cov[0].any()
    # Yaw uncertainty only grows; position variance about fixed axes may shrink when the
    # route heads back towards its start (the yaw-position correlation), but grows overall.
    assert np.all(np.diff(cov[:, 5, 5]) >= 0) and cov[-1, 5, 5] > cov[10, 5, 5] > 0
    pos_var = cov[:, 0, 0] + cov[:, 1, 1]
    assert pos_var[-1] > 10 * pos_var[10] > 0
    for c in cov[1:]:
        np.testing.assert_allclose(c, c.T, atol=1e-15)
        assert np.linalg.eigvalsh(c)[0] > 0
    ends = np.array(ends)
    emp = np.cov(ends.T)
    pred = cov[-1][np.ix_([0, 1, 5], [0, 1, 5])]
    # Linearised propagation vs 300 samples: the same spread up to sampling error and the
    # linearisation (the position spread is not Gaussian once the yaw error reaches degrees).
    np.testing.assert_allclose(np.diag(emp), np.diag(pred), rtol=0.35)
    assert np.all(tr.twist_covariance[1:, 0, 0] > 0)


def test_bad_odometry_noise_is_refused():
    from bags_tools.synth.odometry import OdometryDrift

    with pytest.raises(ValueError, match="noise scale"):
        OdometryDrift().scaled(-1)
    with pytest.raises(ValueError, match="forward_sigma"):
        OdometryDrift(forward_sigma=-0.1)
    with pytest.raises(ValueError, match="finite"):
        OdometryDrift(scale_bias=float("nan"))


def test_cli_writes_drifting_odom_and_exact_ground_truth(tmp_path, capsys):
    bag_frames = pytest.importorskip("bags_tools.frames")
    from bags_tools import cli

    out = tmp_path / "drift"
    assert cli.main(["synth", str(out), "--seed", "1", "--envs", "city", "--frames-per-env", "40",
                     "--size", "32x48", "--quiet"]) == 0
    back = list(bag_frames.read_frames(out))
    ref = list(world.generate(1, ["city"], 40, (32, 48)))
    for a, b in zip(back, ref):
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-9)  # ground truth exact
    odom_back = np.array([a.extra.get("odom_pose", a.pose) for a in back])
    odom_ref = np.array([b.extra["odom_pose"] for b in ref])
    np.testing.assert_allclose(odom_back, odom_ref, atol=1e-9)
    assert np.abs(odom_ref[-1, :3] - ref[-1].pose[:3]).max() > 1e-3
    exact = tmp_path / "exact"
    assert cli.main(["synth", str(exact), "--envs", "city", "--frames-per-env", "6", "--size", "32x48",
                     "--odom-noise", "0", "--quiet"]) == 0
    assert all("odom_pose" not in r.extra for r in bag_frames.read_frames(exact))  # odometry == ground truth
    assert cli.main(["synth", str(tmp_path / "bad"), "--odom-noise", "-1"]) == 2
    assert "--odom-noise" in capsys.readouterr().err


# ---------------------------------------------------------------- the camera's mount


def test_the_camera_rides_on_base_link_at_the_mount():
    from airloop_core.geometry import pose_to_matrix
    from airloop_core.verification.frames import OPTICAL_BODY_T_CAMERA

    env = world.SynthEnvironment(2, "forest", 300, SMALL)
    np.testing.assert_array_equal(env.body_T_camera, MOUNT.body_T_camera)
    np.testing.assert_allclose(MOUNT.body_T_camera[:3, 3], [0.3, 0.1, 1.2])
    for i in (0, 77, 299):
        # world <- optical, both ways: through base_link and the mount, and through the rendered camera
        via_base = pose_to_matrix(env.poses[i]) @ env.body_T_camera
        np.testing.assert_allclose(via_base, pose_to_matrix(env.camera_poses[i]) @ OPTICAL_BODY_T_CAMERA, atol=1e-12)
        np.testing.assert_allclose(env.camera_xyz[i], env.camera_poses[i][:3])
    # turned 10 degrees left of the base, ahead of it along its heading
    d = np.rad2deg(env.camera_yaw - env.yaw)
    np.testing.assert_allclose(wrap_angle_deg(d), MOUNT.yaw_deg, atol=1e-9)
    ahead = env.camera_xyz[:, :2] - env.xyz[:, :2]
    heading = np.stack([np.cos(env.yaw), np.sin(env.yaw)], 1)
    np.testing.assert_allclose(np.sum(ahead * heading, 1), MOUNT.x, atol=1e-12)
    # the images are rendered from the camera, not from the base
    x, y, z = env.camera_xyz[77]
    np.testing.assert_array_equal(env.render(77)[1], env.caster.render(x, y, z, env.camera_yaw[77])[1])


def test_the_synthetic_bag_carries_the_mount_on_a_latched_tf_static(tmp_path):
    """Read by mcap's own reader: one /tf_static at the start (the mount is the same in both environments),
    offered transient local; odometry of base_link in odom; images and camera info in the optical frame."""
    import yaml
    from mcap.reader import make_reader

    from airloop_core.geometry import pose_to_matrix
    from bags_tools import typestore as ts
    from bags_tools.frames import read_frames, write_bag
    from bags_tools.records import TOPIC_CAMERA_INFO, TOPIC_IMAGE, TOPIC_ODOM, TOPIC_TF_STATIC

    recs = list(world.generate(3, ["meadow_summer", "city"], 4, (32, 48)))
    counts = write_bag(recs, tmp_path / "b", quiet=True)
    assert counts[TOPIC_TF_STATIC] == 1
    with open(tmp_path / "b" / "b.mcap", "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        msgs = [(ch.topic, sc.name, m.log_time, ts.jazzy().deserialize_cdr(m.data, sc.name))
                for sc, ch, m in reader.iter_messages(log_time_order=True)]
    (channel,) = [c for c in summary.channels.values() if c.topic == TOPIC_TF_STATIC]
    (qos,) = yaml.safe_load(channel.metadata["offered_qos_profiles"])
    assert qos["durability"] == "transient_local" and qos["reliability"] == "reliable"
    tf = [(t, name, msg) for topic, name, t, msg in msgs if topic == TOPIC_TF_STATIC]
    assert len(tf) == 1 and tf[0][1] == "tf2_msgs/msg/TFMessage"
    assert tf[0][0] == min(t for _, _, t, _ in msgs)   # before the first image
    edges = {}
    for t in tf[0][2].transforms:
        assert t.header.stamp.sec * 10**9 + t.header.stamp.nanosec == tf[0][0]
        tr, q = t.transform.translation, t.transform.rotation
        edges[(t.header.frame_id, t.child_frame_id)] = pose_to_matrix([tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w])
    assert set(edges) == {(BASE_FRAME, CAMERA_FRAME), (CAMERA_FRAME, OPTICAL_FRAME)}
    np.testing.assert_allclose(edges[(BASE_FRAME, CAMERA_FRAME)] @ edges[(CAMERA_FRAME, OPTICAL_FRAME)],
                               MOUNT.body_T_camera, atol=1e-12)
    odom = [m for topic, _, _, m in msgs if topic == TOPIC_ODOM]
    assert {(m.header.frame_id, m.child_frame_id) for m in odom} == {("odom", BASE_FRAME)}
    assert {m.header.frame_id for topic, _, _, m in msgs if topic in (TOPIC_IMAGE, TOPIC_CAMERA_INFO)} \
        == {OPTICAL_FRAME}
    # and back into records as write_bag takes them
    back = list(read_frames(tmp_path / "b"))
    assert [b.extra.get("body_frame") for b in back] == [BASE_FRAME] * len(recs)
    assert [("tf_static" in b.extra) for b in back] == [True] + [False] * (len(recs) - 1)
    for (pa, ca, a), (pb, cb, b) in zip(back[0].extra["tf_static"], recs[0].extra["tf_static"]):
        assert (pa, ca) == (pb, cb)
        np.testing.assert_allclose(a, b, atol=1e-15)
