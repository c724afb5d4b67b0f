# A loop-closure candidate: the QUERY keyframe (newer, just observed) is
# believed to revisit the place of the MATCH keyframe (older, from the database).
#
# Mapping onto the peers' messages (their real field names):
#
# pose_graph_tools_msgs/PoseGraphEdge (Kimera-RPGO, Kimera-Multi, Hydra): an edge
#   key_from -> key_to whose pose is key_to's pose in key_from's frame:
#     key_from   = match_keyframe_id
#     key_to     = query_keyframe_id
#     pose       = relative_pose_match_query
#     covariance = covariance                  (both are covariances)
#     type       = LOOPCLOSE
#     robot_from = match_robot, robot_to = query_robot   (empty: the publishing robot)
#
# rtabmap_msgs/Link: rtabmap links a loop closure from the NEW node to the OLD
#   one (fromId -> toId), transform = toId's pose in fromId's frame:
#     fromId      = query_keyframe_id          (int32: map into the consumer's ids)
#     toId        = match_keyframe_id
#     transform   = inverse(relative_pose_match_query)   (= T_query_match)
#     type        = 1 (kGlobalClosure)
#     information = an INFORMATION matrix, not a covariance (see below), for
#                   the inverted transform
#
# Information matrix from the covariance: info = inverse(reshape(covariance, 6, 6)).
# A consumer that inverts the edge (rtabmap) first carries the covariance over
# to the inverted pose with the adjoint of T_match_query (cov' = Ad cov Ad^T in
# its own perturbation convention); GTSAM orders (rotation, translation), so a
# GTSAM consumer also permutes the blocks. An all-zero covariance (unverified)
# has no inverse: it carries no geometric information.
#
# header.stamp    = the QUERY image's stamp (copied from the sensor header)
# header.frame_id = the BODY frame the relative pose is expressed in (the odometry's
#                   child_frame_id, e.g. base_link); the query image's frame only when the
#                   odometry names no child frame (geometry_msgs/PoseStamped input)

std_msgs/Header header

uint64 query_keyframe_id                 # newer keyframe (PoseGraphEdge key_to, rtabmap fromId)
builtin_interfaces/Time query_stamp      # stamp of the query image
uint64 match_keyframe_id                 # older keyframe (PoseGraphEdge key_from, rtabmap toId)
builtin_interfaces/Time match_stamp      # stamp of the matched image

float32 similarity                       # cosine similarity of the descriptors, in [-1, 1]
string environment                       # environment the query was seen in
uint64 model_version                     # training step of the model that made the QUERY descriptor
# Model version of the MATCH keyframe's stored descriptor. The database re-embeds its
# keyframes a slice at a time after the model moves (reembed.*), so it can be older than
# model_version: equal = like compared with like; older = the pair mixed versions (the
# match is re-embedded later). Without re-embedding: the version the match was first described with.
uint64 match_model_version

# Robots (a fleet of nodes sharing keyframes, fleet.enabled; like pose_graph_tools_msgs/
# PoseGraphEdge robot_from / robot_to). Empty = this robot, the node that published the
# candidate: both are empty for a loop within one robot's own keyframes. An INTER-ROBOT
# candidate names both: query_robot = this node's fleet.robot_id, match_robot = the robot
# whose shared keyframe (airloop_msgs/SharedKeyframe) matched; match_keyframe_id and
# match_stamp are then that robot's ids and stamps, and relative_pose_match_query is the
# query body's pose in the OTHER robot's body frame at match_stamp, and model_version is
# this node's query model (the match descriptor came from the other robot's model of the
# same model_family, at its SharedKeyframe.model_version). A single-robot backend
# must skip candidates whose match_robot is not empty.
string query_robot
string match_robot

# How the match was proposed: "appearance" (descriptor retrieval, the top matches by similarity)
# or "proximity" (the backend's map poses put the query near the match once today's session is
# tied into an older map: proposed whatever the descriptor similarity, then verified as any
# other). A backend treats both alike; the field tells a user which way a loop was found.
string source

# Relative pose T_match_query: the query keyframe's BODY pose expressed in the
# match keyframe's body frame, the frame the odometry describes, so that
#   T_world_query = T_world_match * T_match_query
# holds for the poses the node receives: the candidate is directly a pose-graph
# edge. The camera's mounting is the node parameter verification.body_T_camera
# (default: the standard optical-frame rotation, camera z forward / x right /
# y down in a body x forward / y left / z up, zero offset: what airloop-bags
# synth renders).
# verified = true: a geometric verifier accepted the pair and filled pose and
# covariance (RGB-D: PnP on the match's depth, metric; monocular, no depth:
# essential matrix, rotation and the DIRECTION of translation only).
# verified = false (only published with verification.required false, or
# verification off): pose is identity and covariance is all zeros.
bool verified
geometry_msgs/Pose relative_pose_match_query
# Row-major 6x6 covariance of xi in  T_match_query = T_hat * Exp(xi)  (a right
# perturbation, i.e. about the QUERY body's axes), order x y z rot_x rot_y rot_z
# (ROS order; metres, radians). Monocular: the translation variances are huge
# (the scale is unknown; 1e4 m^2 by default): use the rotation, not the
# translation. All zero when unverified.
float64[36] covariance
