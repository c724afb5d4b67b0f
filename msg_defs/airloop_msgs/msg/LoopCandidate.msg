# A loop-closure candidate: the QUERY keyframe (newer, just observed) is
# believed to revisit the place of the MATCH keyframe (older, from the database).
#
# Edge direction, stated once for every consumer:
#   from = match (older keyframe, id match_keyframe_id)
#   to   = query (newer keyframe, id query_keyframe_id)
# i.e. the pose-graph edge is  match -> query, as in pose_graph_tools
# PoseGraphEdge (key_from = match_keyframe_id, key_to = query_keyframe_id) and
# rtabmap Link (from_id = match, to_id = query).
#
# header.stamp    = the QUERY image's stamp (copied from the sensor header)
# header.frame_id = the QUERY image's frame

std_msgs/Header header

uint64 query_keyframe_id                 # newer keyframe (edge "to")
builtin_interfaces/Time query_stamp      # stamp of the query image
uint64 match_keyframe_id                 # older keyframe (edge "from")
builtin_interfaces/Time match_stamp      # stamp of the matched image

float32 similarity                       # cosine similarity of the descriptors, in [-1, 1]
string environment                       # environment the query was seen in
uint64 model_version                     # training step of the model that made both descriptors

# Relative pose T_match_query: the query camera's pose expressed in the match
# camera's frame (so  T_world_query = T_world_match * T_match_query).
# Only meaningful when verified is true (a geometric verifier filled it in);
# otherwise pose is identity and covariance is all zeros.
bool verified
geometry_msgs/Pose relative_pose_match_query
float64[36] covariance                   # row-major 6x6 (x y z rot_x rot_y rot_z); all zero when unverified
