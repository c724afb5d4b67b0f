"""The node's parameter table, part 2: the model, lifelong training and the pose labels it learns from.

One home for each default and each list of names: the learner's parameters
(``training.*``, ``model.bn_mode``) take their defaults from
:class:`airloop_core.learner.LearnerConfig`, except those the lifelong
benchmark tuned (``TUNED``), and map onto its fields (:func:`airloop_ros.settings.learner_config`);
backbone, method, store, variant and BatchNorm mode names come from the registries in ``airloop_core``.
"""

from __future__ import annotations

from airloop_core.learner import STORES, LearnerConfig
from airloop_core.methods import METHODS, VARIANTS
from airloop_core.model import BACKBONES
from airloop_core.model.descriptor import BN_MODES
from airloop_ros.settings.spec import ParamSpec

__all__ = ["LEARNING", "TUNED"]

_LEARNER = LearnerConfig()


# The node's training defaults come from the lifelong benchmark: AirLoop's settings chosen on the
# validation split by bench/tune_lifelong.py (docs/results/forgetting_tuning/chosen.yaml; a test
# checks the two agree). The adverse benchmark's choice (docs/results/adverse/table1.yaml: lambdas
# x0.1, 1 step per keyframe; its later margin stage: 0.3) was tried in the real-time node and
# did worse there (docs/results/demo), so the node keeps these, measured in real time before.
# The learner's own defaults stay the authors' code's.
TUNED = {"lr": 0.003, "momentum": 0.0, "margin": 0.1, "variant": "reference", "steps_per_frame": 0.5,
         "lambda_scale": 1.0}


def _learner(name: str, field: str, description: str, min=None, max=None, choices=None, default=None) -> ParamSpec:
    """A parameter that is a LearnerConfig field; its default is the learner's unless given."""
    return ParamSpec(name, getattr(_LEARNER, field) if default is None else default, description, min, max,
                     choices, learner_field=field)


LEARNING: tuple[ParamSpec, ...] = (
    # ---- model
    ParamSpec("model.backbone", "efficientnet_lite0", "Descriptor backbone.", choices=tuple(BACKBONES)),
    ParamSpec("model.dim", 1024, "Descriptor dimension.", 1, 65536),
    ParamSpec("model.input_height", 120, "Network input height (images are resized to it).", 8, 4096),
    ParamSpec("model.input_width", 160, "Network input width.", 8, 4096),
    ParamSpec("model.imagenet_norm", True, "Normalise inputs as the pretrained backbone expects."),
    ParamSpec("model.freeze_stages", 0, "Backbone stages kept frozen during training.", 0, 64),
    _learner("model.bn_mode", "bn_mode", "BatchNorm during online training: 'frozen' keeps the pretrained "
             "running statistics (affine parameters still learn); 'train' updates them from each 12-image "
             "batch, which drifts them and lowers recall (docs/results/synth_bnfrozen_sweep).",
             choices=BN_MODES, default="frozen"),
    ParamSpec("model.weights", "", "Backbone weights file; empty = the backbone's default weights."),
    ParamSpec("model.device", "cpu", "Torch device for training and inference (cpu, cuda, cuda:0, ...)."),
    ParamSpec("torch_threads", 0, "torch.set_num_threads for this process; 0 leaves torch's default.", 0, 256),
    # ---- lifelong training
    ParamSpec("training.enabled", True, "Train the model online (training.mode says where); off: no step and no "
              "new memory, the descriptor stays as it is. A runtime change takes effect at the next step."),
    _learner("training.method", "method", "Lifelong method (airloop_core.methods).", choices=tuple(METHODS)),
    _learner("training.lr", "lr", "SGD learning rate.", 0.0, 10.0, default=TUNED["lr"]),
    _learner("training.momentum", "momentum", "SGD momentum (reference code 0, paper 0.9).", 0.0, 1.0,
             default=TUNED["momentum"]),
    _learner("training.margin", "margin", "Triplet margin on cosine similarity (reference code 1.0).", 0.0, 2.0,
             default=TUNED["margin"]),
    _learner("training.triplets_per_step", "triplets_per_step", "Anchors per step (each with one positive, one "
             "negative).", 1, 1024),
    _learner("training.negative_pool", "negative_pool", "Candidate negatives drawn per anchor; a step trains "
             "on the one whose descriptor is most like the anchor's (1: a uniform negative, as the paper).",
             1, 256),
    _learner("training.min_frames", "min_frames", "No training until the memory holds this many keyframes.",
             1, 1000000),
    _learner("training.memory_capacity", "memory_capacity", "Replay memory size (FIFO, per environment).",
             2, 1000000),
    ParamSpec("training.memory_max_ram_share", 0.5, "Refuse to start when the memory's relation matrix "
              "(training.memory_capacity^2 bytes) would take more than this share of the machine's RAM.", 0.001, 1.0),
    _learner("training.reset_memory_per_env", "reset_memory_per_env", "Clear the memory at each new "
             "environment (as the paper)."),
    _learner("training.store", "store", "What the memory keeps: frames, or the frozen trunk's features "
             "(needs model.freeze_stages > 0; much faster steps on a CPU).", choices=STORES),
    _learner("training.variant", "variant", "Method terms as in the paper or as in the authors' code.",
             choices=VARIANTS, default=TUNED["variant"]),
    ParamSpec("training.lambda_scale", TUNED["lambda_scale"], "Weight of the method's terms (RMAS, RKD, "
              "EWC, ...) as a multiple of their default lambdas (airloop_core.methods; 1 = the authors' code's).",
              0.0, 1e6),
    _learner("training.seed", "seed", "Seed of the triplet sampler and the model initialisation.", 0, 2**31 - 1),
    ParamSpec("training.cross_session_positives", True, "A verified loop to an older session's keyframe "
              "(another condition of the same place) brings that keyframe into the training memory as a "
              "positive of today's: the descriptor learns the change. Needs the older keyframe's thumbnail "
              "(reembed.enabled keeps them); one without is counted cross_session_positive_no_image."),
    ParamSpec("training.snapshot_every_steps", 10, "Copy the training weights for inference every N steps.",
              1, 1000000),
    ParamSpec("training.steps_per_keyframe", TUNED["steps_per_frame"], "Training steps owed per keyframe "
              "stored in the memory (the floor). A step the memory cannot serve yet (fewer than "
              "training.min_frames keyframes of the environment) keeps its credit until it can, up to the "
              "steps that min_frames keyframes owe; beyond that it is forgiven (steps_forgiven). 0 = train "
              "as fast as the CPU allows.", 0.0, 1000.0),
    ParamSpec("training.max_steps_per_s", 0.0, "Extra training steps per second beyond the owed ones, taken "
              "when the CPU is free (thread mode: no retrieval or verification queued; process mode: the "
              "learner's lower priority); 0 = the owed steps only.", 0.0, 1000.0),
    ParamSpec("training.mode", "thread", "Where the learner runs: 'thread' (a thread of the node, yielding to "
              "retrieval and verification) or 'process' (a process of its own at a lower priority: "
              "airloop_ros.pipeline.training.learner_process).", choices=("thread", "process")),
    ParamSpec("training.process_threads", 1, "Process mode: torch threads of the learner process.", 1, 256),
    ParamSpec("training.process_nice", 10, "Process mode: how much lower the learner process's CPU priority is "
              "(nice increment): the node's callbacks, retrieval and verification come first.", 0, 19),
    ParamSpec("training.process_restart_s", 1.0, "Process mode: first wait before restarting a learner process "
              "that died (doubles on each failure, at most 30 s; back to this after 10 s up).", 0.0, 3600.0),
    ParamSpec("training.idle_after_s", 30.0, "Idle consolidation: this long without an image (the robot is "
              "parked or charging), train training.idle_steps steps on the memory, re-embed the database "
              "and save the state; once per idle period (0 = never; the ~/consolidate service does it on "
              "request).", 0.0, 1e6),
    ParamSpec("training.idle_steps", 300, "Steps of one idle consolidation (or ~/consolidate with steps 0); an "
              "image arriving ends it early.", 1, 10000000),
    ParamSpec("training.idle_reembed_wait_s", 300.0, "How long a consolidation waits for the re-embedding of the "
              "database before it saves the state anyway (the rest follows after the save).", 0.0, 1e6),
    ParamSpec("training.queue_size", 256, "Keyframes waiting to be pushed into the memory; when full the oldest "
              "is dropped (reason memory_queue_full).", 1, 100000),
    # ---- pose labels for training
    ParamSpec("labels.pos_dist_m", 2.0, "Positive pair: within this distance ...", 0.0, 1e6),
    ParamSpec("labels.pos_yaw_deg", 30.0, "... and this heading difference.", 0.0, 180.0),
    ParamSpec("labels.neg_dist_m", 6.0, "Negative pair: at least this far apart ...", 0.0, 1e6),
    ParamSpec("labels.neg_yaw_deg", 60.0, "... or at least this heading difference.", 0.0, 180.0),
    ParamSpec("labels.pose_source", "odometry", "Poses the memory is labelled from: the odometry, or the pose "
              "graph backend's optimised keyframe poses (labels.backend_path_topic) as they arrive.",
              choices=("odometry", "backend")),
    ParamSpec("labels.backend_path_topic", "airloop_pose_graph/path", "nav_msgs/Path of optimised keyframe "
              "poses (stamped with the keyframe image stamps) read with labels.pose_source backend; relative."),
)
