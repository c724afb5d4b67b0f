"""The loop-closure node's /diagnostics statuses, built from one engine status view (``Engine.status``).

Pure functions of that view and the node's configuration sections: ``airloop_ros.loop_node.node`` only gathers
what they need (the silence of each input, the camera mount in use) and publishes the array.
"""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from airloop_ros.settings import DiagnosticsConfig, OdomConfig, TrainingConfig

__all__ = ["fleet_status", "inputs_status", "proximity_status", "retrieval_status", "training_status",
           "verification_status", "without_pose_warning"]


def _kv(pairs) -> list:
    return [KeyValue(key=k, value=str(x)) for k, x in pairs]


def without_pose_warning(counts: dict, values: dict, odom: OdomConfig, share: float = 0.2, after: int = 20) -> str:
    """The inputs WARN when more than ``share`` of the frames (once ``after`` were processed) found no
    odometry at their stamp: says why (the measured lag against odom.wait_s, or no odometry near the
    images) and which parameter to change; empty otherwise."""
    n, missing = counts.get("frames_processed", 0), counts.get("frames_without_pose", 0)
    if n < after or missing <= share * n:
        return ""
    lag = values.get("odom_lag_s")
    why = (f"odometry lags the images by {lag:.2f} s, more than odom.wait_s {odom.wait_s:g}: raise odom.wait_s"
           if lag is not None and lag > odom.wait_s else
           f"no odometry within odom.tolerance_s {odom.tolerance_s:g} of the image stamps (clocks or frames "
           "apart, odometry gaps over odom.max_gap_s?)")
    return f"{missing} of {n} frames without pose: {why}"


def inputs_status(name: str, s: dict, odom: OdomConfig, diagnostics: DiagnosticsConfig,
                  silent: dict[str, float]) -> DiagnosticStatus:
    """Arrivals, drops by reason, frames without pose; STALE while an input is silent (``silent``: seconds
    since each input's last message)."""
    c, r, v = s["counts"], s["rates"], s["values"]
    kv = _kv
    drops = s["drops"]
    stale_after = diagnostics.stale_after_s
    stale = [f"no {k} for {x:.1f} s" for k, x in silent.items() if stale_after > 0 and x >= stale_after]
    gaps = s["image_stamps"]
    ratio = gaps["received_ratio"]
    inputs = DiagnosticStatus(name=f"{name}: inputs", hardware_id=name)
    inputs.values = kv([
        ("image_silent_s", f"{silent['image']:.1f}"),
        ("odom_silent_s", f"{silent['odometry']:.1f}"),
        ("image_rate_hz", f"{r.get('images', 0.0):.2f}"),
        ("image_stamp_rate_hz", f"{gaps['stamp_rate_hz']:.2f}"),
        ("image_stamp_gaps", gaps["gaps"]),
        ("image_frames_missing", gaps["missing"]),
        ("image_received_ratio", "" if ratio is None else f"{ratio:.2f}"),
        ("odom_rate_hz", f"{r.get('odom', 0.0):.2f}"),
        ("images", c.get("images", 0)),
        ("odom_messages", c.get("odom", 0)),
        ("frames_without_pose", c.get("frames_without_pose", 0)),
        ("odom_lag_s", f"{v.get('odom_lag_s', 0.0):.3f}"),
        ("keyframes_without_pose", c.get("keyframes_without_pose", 0)),  # not published on ~/keyframes
        ("odom_resets", c.get("odom_resets", 0)),
        ("image_queue", s["image_queue"]),
        ("dropped_total", sum(drops.values())),
    ] + [(f"dropped.{k}", n) for k, n in sorted(drops.items())])
    dropped = f"{sum(drops.values())} inputs dropped" if drops else ""
    # frames lost before they reached the node (DDS, network): only the stamps show it
    lost = (f"image loss: {ratio:.0%} of the frames the stamps imply arrive "
            f"({gaps['missing']} missing in {gaps['gaps']} gaps)") if gaps["lossy"] else ""
    warn = [m for m in (lost, dropped, without_pose_warning(c, v, odom)) if m]
    if stale:   # a silent input outranks drops: nothing new is being detected
        inputs.level, inputs.message = DiagnosticStatus.STALE, "; ".join(stale + warn)
    elif warn:
        inputs.level, inputs.message = DiagnosticStatus.WARN, "; ".join(warn)
    else:
        inputs.level, inputs.message = DiagnosticStatus.OK, "ok"
    return inputs


def training_status(name: str, s: dict, training: TrainingConfig) -> DiagnosticStatus:
    """The learner: steps owed and done, the memory, losses; ERROR when training stopped, WARN while the
    learner process is down."""
    c, r, v = s["counts"], s["rates"], s["values"]
    kv = _kv
    train = DiagnosticStatus(name=f"{name}: training", hardware_id=name)
    train.values = kv([
        ("enabled", s["training_enabled"]),
        ("method", training.method),
        ("model_version", s["model_version"]),
        ("mode", training.mode),
        ("learner_pid", s["learner_pid"] or ""),
        ("learner_restarts", c.get("learner_restarts", 0)),
        ("learner_keyframes_lost", c.get("learner_keyframes_lost", 0)),
        ("learner_steps_carried", c.get("learner_steps_carried", 0)),
        ("learner_late_replies", c.get("learner_late_replies", 0)),
        ("steps", c.get("train_steps", 0)),
        ("steps_owed", c.get("train_steps_owed", 0)),
        ("steps_owed_done", c.get("train_steps_owed_done", 0)),
        ("steps_unservable", c.get("train_steps_unservable", 0)),
        ("steps_forgiven", c.get("train_steps_forgiven", 0)),
        ("steps_extra", c.get("train_steps_extra", 0)),
        ("steps_idle", c.get("train_steps_idle", 0)),
        ("consolidations", c.get("consolidations", 0)),
        ("steps_per_s", f"{r.get('train_steps', 0.0):.3f}"),
        ("memory_fill", s["memory_fill"]),
        ("memory_capacity", s["memory_capacity"]),
        ("memory_queue", s["memory_queue"]),
        ("environment", s["environment"]),
        ("learner_environment", s["learner_environment"] or ""),
        ("environments_learned", c.get("environments", 0)),
        ("error", s["training_error"] or ""),
        ("state_adopted", v.get("state_adopted", "")),
    ] + [(f"loss.{k}", f"{x:.6g}") for k, x in sorted(s["last_losses"].items())])
    threads = s["threads"]
    if s["training_error"] or not threads.get("airloop-trainer", True):
        train.level = DiagnosticStatus.ERROR
        train.message = f"training stopped: {s['training_error'] or 'trainer thread died'}"
    elif s["learner_down"]:
        # the node serves with the last snapshot meanwhile: degraded, not broken
        train.level = DiagnosticStatus.WARN
        train.message = f"learner process down ({s['learner_down']}), restarting; serving model version " \
                        f"{s['query_model_version']}"
    elif not s["training_enabled"]:
        train.level, train.message = DiagnosticStatus.OK, "disabled"
    elif s["memory_fill"] < training.min_frames:
        train.level, train.message = DiagnosticStatus.OK, "waiting for keyframes"
    else:
        train.level, train.message = DiagnosticStatus.OK, "training"
    return train


def retrieval_status(name: str, s: dict) -> DiagnosticStatus:
    """Keyframes, candidates, the database and its re-embedding; ERROR when a thread died."""
    c, r, v = s["counts"], s["rates"], s["values"]
    kv = _kv
    threads = s["threads"]
    ret = DiagnosticStatus(name=f"{name}: retrieval", hardware_id=name)
    ret.values = kv([
        ("keyframes", c.get("keyframes", 0)),
        ("keyframe_rate_hz", f"{r.get('keyframes', 0.0):.2f}"),
        ("candidates", c.get("candidates", 0)),
        ("database_size", s["database_size"]),
        ("database_model_version", s["database_version"]),
        ("query_model_version", s["query_model_version"]),
        ("thumbnail_bytes", s["thumbnail_bytes"]),
        ("reembeds", c.get("reembeds", 0)),
        ("last_reembed_s", f"{v.get('last_reembed_s', 0.0):.3f}"),
        ("next_keyframe_id", s["next_keyframe_id"]),
    ])
    dead = [t for t, alive in threads.items() if not alive and t != "airloop-trainer"]
    ret.level, ret.message = (DiagnosticStatus.ERROR, f"threads died: {dead}") if dead \
        else (DiagnosticStatus.OK, "ok")
    return ret


def verification_status(name: str, s: dict, extrinsics: dict, extrinsics_warning: str) -> DiagnosticStatus:
    """Geometric verification: tries, acceptances, rejections by reason, the camera mount in use."""
    c = s["counts"]
    st = DiagnosticStatus(name=f"{name}: verification", hardware_id=name)
    by_prefix = sorted((k, n) for k, n in c.items() if k.startswith(("verification_rejected.",
                                                                     "verification_skipped.",
                                                                     "verification_mono.")))
    tried, accepted = c.get("verifications", 0), c.get("verifications_accepted", 0)
    st.values = [KeyValue(key=k, value=str(x)) for k, x in [
        ("tried", tried),
        ("accepted", accepted),
        ("rejected", tried - accepted),
        ("candidates_verified", c.get("candidates_verified", 0)),
        ("queue", s.get("verification_queue", 0)),
        ("time_median_ms", f"{1e3 * s.get('verification_time_median_s', 0.0):.2f}"),
        ("time_p99_ms", f"{1e3 * s.get('verification_time_p99_s', 0.0):.2f}"),
        ("time_window", s.get("verification_time_window", 0)),
        ("depth_images", c.get("depth_images", 0)),
        ("without_depth", c.get("verification_without_depth", 0)),
        ("depth_shed", c.get("verification_depth_shed", 0)),   # registrations skipped under load
        ("positive_labels", c.get("positive_labels", 0)),
    ] + by_prefix]
    st.values += [KeyValue(key=k, value=str(x)) for k, x in extrinsics.items()]
    warn = [m for m in ("no valid CameraInfo: nothing verified"
                        if c.get("verification_skipped.no_camera_info", 0) and not c.get("verifications", 0)
                        else "", extrinsics_warning) if m]
    st.level, st.message = (DiagnosticStatus.WARN, "; ".join(warn)) if warn else (DiagnosticStatus.OK, "ok")
    return st


def proximity_status(name: str, s: dict) -> DiagnosticStatus:
    """Tie-in to the older map and the proximity loops it brought (airloop_ros/pipeline/proximity.py)."""
    c = s["counts"]
    refused = {k: n for k, n in s["drops"].items() if k.startswith(("map_pose", "cross_session", "hypothesis"))}
    st = DiagnosticStatus(name=f"{name}: proximity", hardware_id=name)
    st.values = [KeyValue(key=k, value=str(x)) for k, x in [
        ("tied_in", s["proximity.tied_in"]),
        ("keyframes_until_tie_in", s["proximity.keyframes_until_tie_in"]),
        ("session_keyframes", s["proximity.session_keyframes"]),
        ("older_keyframes_placed", s["proximity.older_keyframes_placed"]),
        ("tie_ins", s["proximity.tie_ins"]),
        ("tie_retractions", s["proximity.tie_retractions"]),
        ("proposals", s["proximity.proposals"]),
        ("hypotheses", s["proximity.hypotheses"]),
        ("hypothesis_proposals", s["proximity.hypothesis_proposals"]),
        # before the tie-in: older sessions' best matches by rank (retrieval.older_session_top_k)
        ("older_session_proposals", c.get("older_session_proposals", 0)),
        ("verified_older_session", c.get("verifications_older_session", 0)),
        ("accepted_older_session", c.get("verifications_older_session_accepted", 0)),
        ("verified_proximity", c.get("verifications_proximity", 0)),
        ("accepted_proximity", c.get("verifications_proximity_accepted", 0)),
        ("candidates_proximity", c.get("candidates_source.proximity", 0)),
        ("candidates_appearance", c.get("candidates_source.appearance", 0)),
        ("cross_session_positives", c.get("cross_session_positives", 0)),
    ] + [(f"refused.{k}", n) for k, n in sorted(refused.items())]]
    if refused:
        st.level, st.message = DiagnosticStatus.WARN, "; ".join(f"{k} {n}" for k, n in sorted(refused.items()))
    elif s["proximity.tie_retractions"] and not s["proximity.tied_in"]:
        st.level, st.message = DiagnosticStatus.WARN, "the backend retracted the tie to the older map"
    else:
        st.level = DiagnosticStatus.OK
        st.message = "tied into the older map" if s["proximity.tied_in"] else "not tied into an older map"
    return st


def fleet_status(name: str, s: dict) -> DiagnosticStatus:
    """The robots heard, what was shared, stored and refused, and whether the fleet is authenticated."""
    c = s["counts"]
    robots = s["fleet_robots"]
    refused = {k: n for k, n in s["drops"].items() if k.startswith("fleet_")}
    st = DiagnosticStatus(name=f"{name}: fleet", hardware_id=name)
    st.values = [KeyValue(key=k, value=str(x)) for k, x in [
        ("robot_id", s["fleet_robot_id"]),
        ("authenticated", s["fleet_authenticated"]),
        ("stored_mib", round(s["fleet_bytes"] / 2**20, 3)),
        ("session", s["fleet_session"]),
        ("model_family", s["fleet_model_family"]),
        ("robots", len(robots)),
        ("publishers_matched", s.get("fleet_matched", ("", ""))[0]),
        ("subscribers_matched", s.get("fleet_matched", ("", ""))[1]),
        ("shared", c.get("fleet_shared", 0)),
        ("shared_without_features", c.get("fleet_shared_without_features", 0)),
        ("received", c.get("fleet_received", 0)),
        ("stored", c.get("fleet_keyframes", 0)),
        ("own_ignored", c.get("fleet_own_ignored", 0)),
        ("evicted", c.get("fleet_evicted", 0)),
        ("robot_restarts", c.get("fleet_robot_restarts", 0)),
        ("refused", sum(refused.values())),
        ("verifications_inter_robot", c.get("verifications_inter_robot", 0)),
        ("verifications_inter_robot_accepted", c.get("verifications_inter_robot_accepted", 0)),
        ("candidates_inter_robot", c.get("candidates_inter_robot", 0)),
    ] + [(f"keyframes.{r}", n) for r, n in robots.items()]
        + [(f"refused.{k}", n) for k, n in sorted(refused.items())]]
    if not s["fleet_authenticated"]:
        # anyone on the DDS domain can claim any robot id: say so until a key is configured
        st.level, st.message = DiagnosticStatus.WARN, "fleet unauthenticated (no fleet.key_file)"
    elif refused:
        st.level, st.message = DiagnosticStatus.WARN, f"{sum(refused.values())} shared keyframes refused"
    elif not robots:
        st.level, st.message = DiagnosticStatus.OK, "no other robot heard yet"
    else:
        st.level, st.message = DiagnosticStatus.OK, f"{len(robots)} other robots"
    return st
