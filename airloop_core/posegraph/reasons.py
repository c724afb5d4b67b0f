"""Why the pose graph refuses or reroutes input: :data:`REASONS` and the :class:`Rejected` it raises."""

from __future__ import annotations

from airloop_core.rejection import ReasonError

__all__ = ["REASONS", "Rejected"]

REASONS = {
    # keyframes
    "keyframe_bad_pose": "keyframe pose has NaN/inf, a quaternion more than 1 % off unit norm, a position beyond "
                         "max_loop_translation_m or a wrong shape",
    "keyframe_bad_stamp": "keyframe stamp is NaN/inf",
    "keyframe_duplicate": "a keyframe with this id is already in the graph",
    "keyframe_out_of_order": "keyframe id or stamp not newer than the newest keyframe",
    "keyframe_jump_held": "keyframe id or stamp jumps implausibly far ahead (max_id_jump, max_stamp_jump_s); held "
                          "until the next keyframe confirms it, so one bad keyframe cannot lock the graph",
    "keyframe_jump_confirmed": "a held far-ahead keyframe was confirmed by the next one (a parked robot) and added",
    "keyframe_jump_refused": "a held far-ahead keyframe was not confirmed by the next keyframe; dropped",
    "keyframe_bad_covariance": "keyframe odometry covariance invalid; the noise model was used",
    "odometry_covariance_inconsistent": "odometry covariance shrank between keyframes; the noise model was used",
    "odometry_jump": "implausible motion between keyframes (odometry reset); a new segment was started",
    "odometry_reset": "the caller reported an odometry reset; a new segment was started",
    "odometry_gap": "odometry was interrupted between keyframes; the edge's covariance was inflated",
    "session_start": "the first keyframe after a loaded earlier session starts a segment of its own (a new "
                     "odometry frame), tied to the old map by loops",
    # loops
    "loop_unknown_keyframe": "loop names a keyframe id that is not (or no longer expected) in the graph",
    "loop_stamp_mismatch": "loop's keyframe stamp differs from the keyframe's stamp",
    "loop_self": "loop joins a keyframe to itself",
    "loop_duplicate": "a loop between these two keyframes is already in the graph",
    "loop_inconsistent": "loop's residual exceeds the consistency gate given the graph's own uncertainty",
    "loop_held": "the graph cannot check this loop alone (its keyframes are in segments no loop ties yet, "
                 "or too loosely tied); it waits for a second loop consistent with it",
    "loop_held_expired": "a held loop saw no consistent second loop within hold_keyframes keyframes; dropped",
    "loop_held_overflow": "too many held loops; the oldest was dropped",
    "loop_held_voucher_rejected": "a held loop was inserted because a second loop vouched for it, then that second "
                                  "loop failed the gate: the held loop was taken out again and waits on",
    "loop_bad_pose": "loop relative pose has NaN/inf, a quaternion more than 1 % off unit norm, or a translation "
                     "beyond max_loop_translation_m",
    "loop_bad_covariance": "loop covariance is missing, non-finite, asymmetric or not positive definite",
    "loop_pending_overflow": "too many loops waiting for their keyframes; the oldest was dropped",
    "loop_pending_expired": "loop waited for a keyframe that never came (a newer one arrived)",
    # optimiser
    "optimizer_error": "GTSAM refused an update; its factors were removed and the graph rebuilt",
}


class Rejected(ReasonError):
    """Input refused by :class:`.graph.PoseGraph`; ``reason`` is a key of :data:`REASONS`."""

    REASONS = REASONS
