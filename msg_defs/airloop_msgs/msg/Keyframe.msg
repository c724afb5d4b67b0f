# A keyframe of airloop_node: the identity that LoopCandidate messages name, and
# the odometry pose the node attached to it, for a pose-graph backend
# (airloop_pose_graph) to make one graph node per keyframe. Keyframes the node
# has no odometry pose for (e.g. images before the first odometry) are not
# published (counted as keyframes_without_pose in the node's diagnostics).
#
# header.stamp    = the keyframe image's stamp (= LoopCandidate.query_stamp when
#                   this keyframe is a candidate's query, match_stamp when its match)
# header.frame_id = the odometry frame the pose is expressed in (e.g. "odom")

std_msgs/Header header

uint64 keyframe_id                       # = LoopCandidate.query_keyframe_id / match_keyframe_id; increasing
string environment                       # environment the keyframe was seen in

# T_odom_body at header.stamp (body = the frame the odometry describes), with its
# covariance as in nav_msgs/Odometry: row-major 6x6 (x y z rot_x rot_y rot_z) about
# the odometry frame's axes, accumulated along the run; all zero = unknown.
geometry_msgs/PoseWithCovariance pose
