"""The node's parameter table, part 1: its inputs (image, odometry, depth, camera info) and keyframe selection."""

from __future__ import annotations

from airloop_core.geometry import QUAT_TOLERANCE
from airloop_ros.settings.spec import ParamSpec

INPUTS: tuple[ParamSpec, ...] = (
    # ---- inputs
    ParamSpec("image.topic", "camera/image_raw", "Camera topic (sensor_msgs/Image: mono8/16, rgb8, bgr8, 8UC3, "
              "rgba8, bgra8, uyvy/yuv422, yuyv/yuv422_yuy2, nv12, nv21, bayer_rggb8/bggr8/gbrg8/grbg8); relative "
              "names resolve in the node's namespace (sensor-data QoS: best effort, keep last 5)."),
    ParamSpec("image.compressed", False, "Subscribe to sensor_msgs/CompressedImage (PNG or JPEG) on "
              "<image.topic>/compressed, where image_transport's compressed plugin publishes, instead of "
              "sensor_msgs/Image on image.topic."),
    ParamSpec("image.max_pixels", 16777216, "Images with more pixels are dropped (reason too_large).", 1, 2**31 - 1),
    ParamSpec("image.queue_size", 64, "Decoded frames waiting for the worker; when full the oldest is dropped "
              "(reason image_queue_full).", 1, 10000),
    ParamSpec("odom.topic", "odom", "Odometry topic used for keyframes and pose labels (relative: in the node's "
              "namespace)."),
    ParamSpec("odom.type", "odometry", "Message type on odom.topic.", choices=("odometry", "pose_stamped")),
    ParamSpec("odom.history_size", 2000, "Odometry samples kept for interpolation.", 2, 1000000),
    ParamSpec("odom.tolerance_s", 0.1, "An image stamp this far outside the odometry history takes the nearest "
              "sample; further out the image has no pose (described and queried, not labelled).", 0.0, 60.0),
    ParamSpec("odom.max_gap_s", 1.0, "Odometry samples further apart than this are not interpolated across.",
              0.0, 600.0),
    ParamSpec("odom.wait_s", 1.0, "How long the worker waits for odometry to catch up with a newer image "
              "(a VIO front end's odometry lags its images by up to ~0.5 s, and the node's own callbacks add "
              "to that under load; the measured lag is odom_lag_s on the inputs diagnostics).", 0.0, 10.0),
    ParamSpec("odom.quat_tolerance", QUAT_TOLERANCE, "Quaternion norm deviation normalised away; larger is rejected "
              "(reason pose_bad_quaternion).", 0.0, 1.0),
    ParamSpec("odom.reset_backward_jump_s", 5.0, "Odometry or images this many seconds older than the newest "
              "are a restart (bag looped): history and keyframe timing reset. Smaller backward steps are "
              "dropped. 0 disables the reset.", 0.0, 1e9),
    ParamSpec("depth.topic", "camera/depth/image_raw", "Depth image topic (sensor_msgs/Image, 32FC1 metres or "
              "16UC1 millimetres, the colour camera's size and intrinsics, registered to its raw image) for metric "
              "verification; relative; empty: monocular verification only."),
    ParamSpec("depth.compressed", False, "Subscribe to sensor_msgs/CompressedImage from image_transport's "
              "compressedDepth plugin (PNG; 16UC1 or 32FC1) on <depth.topic>/compressedDepth instead of "
              "sensor_msgs/Image on depth.topic."),
    ParamSpec("depth.tolerance_s", 0.05, "A depth image pairs with the colour image whose stamp is this close "
              "(the nearest one; unsynchronised RGB-D cameras stamp the two tens of ms apart).", 0.0, 10.0),
    ParamSpec("depth.buffer_size", 96, "Depth images kept waiting for their colour keyframe: those of frames "
              "still queued for the worker (a frame that is no keyframe lets its depth go), so at least "
              "image.queue_size (when it is full the oldest leave; a "
              "keyframe that lost its depth so is counted: depth_evicted; a depth image that never met a colour "
              "image: depth_unmatched).", 1, 10000),
    ParamSpec("depth.wait_s", 0.3, "How long verification waits for a keyframe's depth image to arrive.",
              0.0, 10.0),
    ParamSpec("camera_info.topic", "camera/camera_info", "sensor_msgs/CameraInfo of the colour camera (K, and D "
              "of plumb_bob, rational_polynomial or equidistant: keypoints are undistorted for verification); "
              "relative. Verification needs it: keyframes before the first valid one are not verified "
              "(reason no_camera_info; a non-zero D of another model is refused: camera_info_distortion_model)."),
    # ---- keyframes
    ParamSpec("keyframes.min_distance_m", 1.5, "New keyframe after moving this far from the last one (0 off).",
              0.0, 1e6),
    ParamSpec("keyframes.min_rotation_deg", 15.0, "New keyframe after turning this much (3-D angle; 0 off).",
              0.0, 180.0),
    ParamSpec("keyframes.max_interval_s", 5.0, "New keyframe after this much time even without motion (0 off).",
              0.0, 1e6),
    ParamSpec("keyframes.min_interval_s", 0.0, "Never two keyframes closer in time than this.", 0.0, 1e6),
)
