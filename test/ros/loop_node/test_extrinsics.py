"""Camera extrinsics from tf or the parameter (airloop_ros.loop_node.extrinsics, no DDS): what the verifier is given
and when the diagnostics WARN."""

from __future__ import annotations

import numpy as np

from airloop_core.geometry import pose_to_matrix
from airloop_ros.loop_node.extrinsics import GRACE_S, Extrinsics
from airloop_ros.settings import NodeConfig, defaults
from bags_tools.synth.mounting import MOUNT


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _make(param=None, tf=True):
    p = defaults()
    if param is not None:
        p["verification.body_T_camera"] = list(param)
    applied, clock = [], Clock()
    return Extrinsics(NodeConfig.from_params(p).verification, apply=applied.append, tf=tf, clock=clock), applied, clock


def _mount(ex):
    ex.add_transforms(MOUNT.static_transforms(), static=True)


def test_tf_gives_the_mount_once_both_frames_are_known_and_then_wins_over_the_default():
    ex, applied, _ = _make()
    _mount(ex)
    assert applied == [] and ex.source == "parameter"   # frame names not known yet
    ex.set_camera_frame("camera_optical_frame")
    ex.set_body_frame("/base_link")
    assert ex.source == "tf" and len(applied) == 1
    np.testing.assert_allclose(applied[0], MOUNT.body_T_camera, atol=1e-12)
    ex.set_body_frame("base_link")
    ex.add_transforms(MOUNT.static_transforms(), static=True)   # the same again: nothing new for the verifier
    assert len(applied) == 1 and ex.warning() == ""
    v = ex.view()
    assert v["extrinsics_source"] == "tf" and v["extrinsics_tf_static"] is True and v["tf_frames"] == 3
    assert v["extrinsics_body_frame"] == "base_link" and v["extrinsics_camera_frame"] == "camera_optical_frame"
    assert v["extrinsics_body_T_camera"].startswith("[0.3 0.1 1.2 ")
    # another body frame that tf does not connect: back to the parameter
    ex.set_body_frame("somewhere_else")
    assert ex.source == "parameter" and len(applied) == 2
    np.testing.assert_allclose(applied[1], pose_to_matrix(defaults()["verification.body_T_camera"]), atol=1e-12)


def test_a_parameter_that_disagrees_with_tf_warns_naming_both_and_tf_is_used():
    wrong = [0.0, 0.0, 1.2, -0.5, 0.5, -0.5, 0.5]   # the height right, the 0.3 m offset and the 10 deg turn missing
    ex, applied, _ = _make(wrong)
    ex.set_body_frame("base_link")
    ex.set_camera_frame("camera_optical_frame")
    assert ex.warning() == "" and ex.source == "parameter"   # set by hand, no tf: nothing to compare
    _mount(ex)
    w = ex.warning()
    assert "tf base_link <- camera_optical_frame" in w and "verification.body_T_camera" in w
    assert "differ by 0.316 m and 10.0 deg; using tf" in w
    np.testing.assert_allclose(applied[-1], MOUNT.body_T_camera, atol=1e-12)
    # a parameter within 1 cm / 1 deg of tf is no disagreement
    close = MOUNT.body_T_camera_pose7
    close[0] += 0.008
    ex2, _, _ = _make(close)
    ex2.set_body_frame("base_link")
    ex2.set_camera_frame("camera_optical_frame")
    _mount(ex2)
    assert ex2.source == "tf" and ex2.warning() == ""


def test_no_tf_and_the_default_warns_when_the_frame_names_differ_after_a_grace():
    ex, applied, clock = _make()
    ex.set_body_frame("base_link")
    ex.set_camera_frame("camera_optical_frame")
    assert ex.warning() == ""           # /tf_static may be a moment behind the first frames
    clock.t += GRACE_S + 0.1
    w = ex.warning()
    assert "'base_link'" in w and "'camera_optical_frame'" in w and "verification.body_T_camera" in w
    assert "on /tf_static or /tf" in w and applied == []
    _mount(ex)                           # tf arrives: the WARN goes
    assert ex.warning() == "" and ex.source == "tf"
    # one name for both (the old synthetic bags), or a body frame not given (PoseStamped): no WARN
    for body, camera in (("camera", "camera"), ("", "camera_optical_frame")):
        ex, _, clock = _make()
        ex.set_body_frame(body)
        ex.set_camera_frame(camera)
        clock.t += 10 * GRACE_S
        assert ex.warning() == "" and ex.source == "parameter"
    # the parameter set by hand and no tf: it is trusted
    ex, _, clock = _make(MOUNT.body_T_camera_pose7)
    ex.set_body_frame("base_link")
    ex.set_camera_frame("camera_optical_frame")
    clock.t += 10 * GRACE_S
    assert ex.warning() == "" and ex.source == "parameter" and ex.view()["extrinsics_parameter_set"] is True


def test_with_tf_off_nothing_is_looked_up_and_the_warning_says_why():
    ex, applied, clock = _make(tf=False)
    _mount(ex)
    ex.set_body_frame("base_link")
    ex.set_camera_frame("camera_optical_frame")
    clock.t += GRACE_S + 1
    assert ex.source == "parameter" and applied == [] and "extrinsics.from_tf is false" in ex.warning()


def test_bad_edges_are_counted_in_the_view_and_change_nothing():
    ex, applied, _ = _make()
    ex.set_body_frame("base_link")
    ex.set_camera_frame("camera_optical_frame")
    _mount(ex)
    ex.add_transforms([("base_link", "camera_link", [np.nan, 0, 0, 0, 0, 0, 1]),
                       ("base_link", "camera_link", [0, 0, 0, 0, 0, 0, 3.0]),
                       ("camera_optical_frame", "base_link", [0, 0, 0, 0, 0, 0, 1])], static=False)
    v = ex.view()
    assert v["tf_refused.non_finite"] == 1 and v["tf_refused.bad_quaternion"] == 1 and v["tf_refused.cycle"] == 1
    assert len(applied) == 1 and v["tf_transforms"] == 2
    np.testing.assert_allclose(ex.current(), MOUNT.body_T_camera, atol=1e-12)
