"""Geometric verification of loop candidates (ROS-free).

features (extract once per keyframe) -> matching -> rgbd (PnP) | monocular
(essential matrix) | depth_registration (ICP of depth samples, its machinery in icp, when the features
find nothing) -> covariance -> frames (camera -> body) -> verifier (accept/reject
rules with reasons); distortion: CameraInfo's lens models, raw <-> ideal pixels.
"""

from .depth_registration import RegistrationConfig, depth_samples, register
from .distortion import (NO_DISTORTION, Distortion, UnsupportedDistortion, check_distortion,
                         check_distortion_in_image, distort_pixels, undistort_pixels)
from .features import KINDS, FeatureConfig, FeatureExtractor, LocalFeatures, depth_metres
from .frames import OPTICAL_BODY_T_CAMERA, camera_to_body, check_body_T_camera
from .matching import match_features
from .verifier import (DEPTH_FALLBACK_REASONS, FALLBACKS, REASONS, VerificationResult, Verifier, VerifierConfig,
                       check_intrinsics)

__all__ = [
    "KINDS", "FeatureConfig", "FeatureExtractor", "LocalFeatures", "depth_metres",
    "OPTICAL_BODY_T_CAMERA", "camera_to_body", "check_body_T_camera", "match_features",
    "DEPTH_FALLBACK_REASONS", "FALLBACKS", "REASONS", "VerificationResult", "Verifier", "VerifierConfig",
    "check_intrinsics", "RegistrationConfig", "depth_samples", "register",
    "NO_DISTORTION", "Distortion", "UnsupportedDistortion", "check_distortion", "check_distortion_in_image",
    "distort_pixels", "undistort_pixels",
]
