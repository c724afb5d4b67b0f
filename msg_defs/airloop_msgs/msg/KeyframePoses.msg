# The pose-graph backend's optimised keyframe poses (airloop_pose_graph ~/keyframe_poses), fed
# back to airloop_node: where each keyframe lies in the map frame and which keyframes one rigid
# map frame holds. Published after each change of the graph, like ~/path, with every keyframe.
#
# header.stamp    = the newest keyframe's image stamp
# header.frame_id = the backend's map frame (graph.map_frame)

std_msgs/Header header

uint64[] keyframe_ids                    # = Keyframe.keyframe_id; one per pose
geometry_msgs/Pose[] poses               # T_map_body of each keyframe
# Per keyframe, the group of odometry segments that accepted loops tie together (union of
# segments; the smallest segment index of the group). Keyframes of one group lie in one
# consistent frame; a keyframe of another group may lie anywhere relative to them. A
# session is "tied in" to an older one when the newest keyframe's group holds keyframes of it.
uint32[] groups

uint64 newest_keyframe_id                # the keyframe the covariance below belongs to
# Marginal covariance of the newest keyframe's pose, row-major 6x6 (x y z rot_x rot_y rot_z) about
# the body axes; all zero = unknown. What a consumer takes as the uncertainty of where today's
# newest keyframe lies in the map.
float64[36] newest_covariance
