# A keyframe one airloop_node shares with the other robots of a fleet (fleet.enabled):
# published on fleet.topic (absolute, one for all robots, e.g. /airloop/fleet/keyframes);
# every node stores the other robots' keyframes (bounded, per robot) and queries its own
# new keyframes against them too (airloop_ros/fleet.py). Everything another robot needs
# to retrieve and geometrically verify a loop against this keyframe, and nothing else
# (no image). A receiver refuses, counting the reason (dropped.fleet_* in the node's
# diagnostics): an empty or over-long robot_id, another model_family or descriptor_dim,
# a descriptor of the wrong length, NaN/inf or zero, a duplicated or replayed keyframe,
# malformed feature arrays or intrinsics, a bad signature (fleet key), a robot not allowed,
# a stamp too far ahead of the receiver's clock.
#
# header.stamp    = the keyframe image's stamp (= LoopCandidate.match_stamp of an
#                   inter-robot candidate against this keyframe)
# header.frame_id = the camera frame of the image

std_msgs/Header header

string robot_id                 # the sender's fleet.robot_id (default: its namespace, /robot1 -> robot1)
uint64 session                  # random per node start: a robot that restarts (ids from 0 again) is told
                                # apart from a replay; its keyframes of the older session are dropped
uint64 sequence                 # one more per message the sender publishes in this session: with a fleet
                                # key, a message whose sequence is not above the last one is a replay
uint64 keyframe_id              # the sender's keyframe id (= its Keyframe.keyframe_id); increasing
string environment              # the environment the keyframe was seen in

# The descriptor. Robots compare descriptors only when their model_family agrees (same
# architecture, input size, dimension and starting weights; fleet.model_family).
string model_family
uint32 descriptor_dim
uint64 model_version            # the sender's training step that made the descriptor
uint8[] descriptor_fp16         # descriptor_dim IEEE 754 half floats, little-endian, L2-normalised

# Verification payload (empty arrays when the sender has none, e.g. verification off or
# fleet.share_features false): N local features of the keyframe image as the sender
# described it (image_height x image_width pixels).
string feature_kind             # "orb" | "sift" | "" (no features)
uint32 image_height
uint32 image_width
float64[9] k                    # camera intrinsics at that image size, row-major
float32[] keypoints             # 2N: u0 v0 u1 v1 ... pixels
uint8[] local_descriptors       # orb: N x 32 bytes; sift: N x 128 half floats, little-endian
uint8[] depth_fp16              # N half floats, metres along the optical axis (NaN unknown); empty: no depth
uint8[] colours                 # 3N: mean RGB around each keypoint; empty: grey image
float32[] white                 # 3: the image's median RGB (with colours), else empty

# With a fleet key (fleet.key_file): HMAC-SHA256 with the key over every field above, in order
# (airloop_ros/fleet_auth.py: signed_bytes); a receiver holding the key refuses a message whose
# signature does not verify before it reads anything else. Empty without a key.
uint8[] signature
