"""The node's typed configuration: one dataclass per parameter prefix, built once from the validated
parameters (:meth:`NodeConfig.from_params`), each part of the node given only the sections it reads.

Types only, no defaults: those, the ranges and the descriptions stay in the one table
(:data:`airloop_ros.settings.table.PARAMS`), from which the YAML and the ROS descriptors are generated
too. Field names are the parameter names less their section, dots as underscores
(``output.lio_sam.enabled`` -> ``output.lio_sam_enabled``); the undotted names go where
:attr:`NodeConfig.UNDOTTED` says (``state_path`` -> ``state.path``). Runtime changes
(:data:`~airloop_ros.settings.table.RUNTIME`) are set on these objects by the node
(:meth:`~airloop_ros.settings.config_base.Config.set`), and every part holding the section sees them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from airloop_ros.settings.config_base import Config, Section, bind
from airloop_ros.settings.table import PARAMS

__all__ = ["CameraInfoConfig", "ComputeConfig", "DepthConfig", "DiagnosticsConfig", "EnvironmentConfig",
           "ExtrinsicsConfig", "FleetConfig", "ImageConfig", "KeyframesConfig", "LabelsConfig", "LifecycleConfig",
           "MemoryConfig", "ModelConfig", "NodeConfig", "OdomConfig", "OutputConfig", "ProximityConfig",
           "ReembedConfig", "RetrievalConfig", "StateConfig", "TrainingConfig", "VerificationConfig", "node_config"]

section = dataclass(slots=True)


@section
class ImageConfig(Section):
    topic: str
    compressed: bool
    max_pixels: int
    queue_size: int


@section
class OdomConfig(Section):
    topic: str
    type: str
    history_size: int
    tolerance_s: float
    max_gap_s: float
    wait_s: float
    quat_tolerance: float
    reset_backward_jump_s: float


@section
class DepthConfig(Section):
    topic: str
    compressed: bool
    tolerance_s: float
    buffer_size: int
    wait_s: float


@section
class CameraInfoConfig(Section):
    topic: str


@section
class KeyframesConfig(Section):
    min_distance_m: float
    min_rotation_deg: float
    max_interval_s: float
    min_interval_s: float


@section
class ModelConfig(Section):
    backbone: str
    dim: int
    input_height: int
    input_width: int
    imagenet_norm: bool
    freeze_stages: int
    bn_mode: str
    weights: str
    device: str


@section
class ComputeConfig(Section):
    torch_threads: int


@section
class TrainingConfig(Section):
    enabled: bool
    method: str
    lr: float
    momentum: float
    margin: float
    triplets_per_step: int
    negative_pool: int
    min_frames: int
    memory_capacity: int
    memory_max_ram_share: float
    reset_memory_per_env: bool
    store: str
    variant: str
    lambda_scale: float
    seed: int
    cross_session_positives: bool
    snapshot_every_steps: int
    steps_per_keyframe: float
    max_steps_per_s: float
    mode: str
    process_threads: int
    process_nice: int
    process_restart_s: float
    idle_after_s: float
    idle_steps: int
    idle_reembed_wait_s: float
    queue_size: int


@section
class LabelsConfig(Section):
    pos_dist_m: float
    pos_yaw_deg: float
    neg_dist_m: float
    neg_yaw_deg: float
    pose_source: str
    backend_path_topic: str


@section
class RetrievalConfig(Section):
    min_similarity: float
    min_similarity_other_environment: float
    older_session_top_k: int
    exclude_recent_s: float
    exclude_recent_keyframes: int
    max_candidates: int
    within_environment: bool


@section
class VerificationConfig(Section):
    enabled: bool
    required: bool
    top_k: int
    queue_size: int
    mono: str
    features: str
    depth_fallback: str
    cloud_points: int
    depth_max_queue: int
    shed_queue: int
    n_features: int
    detect_width: int
    body_T_camera: list[float]
    positive_labels: bool


@section
class ExtrinsicsConfig(Section):
    from_tf: bool
    dynamic_tf: bool


@section
class ProximityConfig(Section):
    enabled: bool
    poses_topic: str
    max_per_keyframe: int
    base_radius_m: float
    n_sigma: float
    drift_per_m: float
    max_radius_m: float
    max_yaw_deg: float
    hypothesis_keyframes: int


@section
class ReembedConfig(Section):
    enabled: bool
    min_version_delta: int
    thumbnail_quality: int
    trunk_cache_mb: int
    batch_size: int


@section
class EnvironmentConfig(Section):
    initial: str
    topic: str
    auto_every_keyframes: int


@section
class OutputConfig(Section):
    lio_sam_enabled: bool
    lio_sam_topic: str
    markers_enabled: bool
    markers_topic: str
    markers_frame_id: str


@section
class FleetConfig(Section):
    enabled: bool
    robot_id: str
    topic: str
    model_family: str
    share_features: bool
    top_k: int
    max_keyframes_per_robot: int
    max_robots: int
    key_file: str
    allowed_robots: str
    max_mib_per_robot: float
    max_mib: float
    max_stamp_ahead_s: float


@section
class StateConfig(Section):
    """The state file and its saving: ``state.*`` and the undotted ``state_path`` (-> ``path``),
    ``load_on_start``, ``autosave_period_s``, ``autosave_include_memory``."""
    path: str
    directory: str
    allow_any_path: bool
    adopt_config: bool
    load_on_start: bool
    autosave_period_s: float
    autosave_include_memory: bool


@section
class LifecycleConfig(Section):
    managed: bool


@section
class MemoryConfig(Section):
    malloc_arenas: int


@section
class DiagnosticsConfig(Section):
    period_s: float
    stale_after_s: float


@bind
@dataclass(slots=True)
class NodeConfig(Config):
    """The loop-closure node's configuration, one attribute per section (see module docstring)."""

    TABLE: ClassVar = PARAMS
    UNDOTTED: ClassVar = {"state_path": ("state", "path"), "load_on_start": ("state", "load_on_start"),
                          "autosave_period_s": ("state", "autosave_period_s"),
                          "autosave_include_memory": ("state", "autosave_include_memory"),
                          "torch_threads": ("compute", "torch_threads")}

    image: ImageConfig
    odom: OdomConfig
    depth: DepthConfig
    camera_info: CameraInfoConfig
    keyframes: KeyframesConfig
    model: ModelConfig
    compute: ComputeConfig
    training: TrainingConfig
    labels: LabelsConfig
    retrieval: RetrievalConfig
    verification: VerificationConfig
    extrinsics: ExtrinsicsConfig
    proximity: ProximityConfig
    reembed: ReembedConfig
    environment: EnvironmentConfig
    output: OutputConfig
    fleet: FleetConfig
    state: StateConfig
    lifecycle: LifecycleConfig
    memory: MemoryConfig
    diagnostics: DiagnosticsConfig


def node_config(p) -> NodeConfig:
    """``p`` as a :class:`NodeConfig`: itself, or built from a complete flat dict (the entry points that
    benches and tests call with the flat form)."""
    return p if isinstance(p, NodeConfig) else NodeConfig.from_params(p)
