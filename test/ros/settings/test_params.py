"""Parameter table, example YAML and the declared ROS parameters agree; bad values are refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from airloop_core.learner import STORES, LearnerConfig
from airloop_core.methods import METHODS, VARIANTS, scaled_lambdas
from airloop_core.model import BACKBONES
from airloop_ros.settings import PARAMS, TUNED, defaults, learner_config, validate

CONFIG = Path(__file__).resolve().parents[3] / "airloop_ros" / "config"
ROOT = Path(__file__).resolve().parents[3]
YAML = CONFIG / "airloop.yaml"
PRESETS = ("synthetic", "indoor_robot", "car")


def flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def test_yaml_lists_every_parameter_with_its_default():
    doc = yaml.safe_load(YAML.read_text())
    assert list(doc) == ["/**"]  # any namespace, any node name
    flat = flatten(doc["/**"]["ros__parameters"])
    assert flat.pop("use_sim_time") is False
    assert set(flat) == {p.name for p in PARAMS}
    for p in PARAMS:
        assert flat[p.name] == p.default, p.name
        assert type(flat[p.name]) is type(p.default), p.name  # 300.0 stays a float for ROS typing


def test_config_folder_holds_the_parameter_file_and_the_presets():
    assert sorted(p.name for p in CONFIG.glob("*.yaml")) == sorted(["airloop.yaml"] + [f"{n}.yaml" for n in PRESETS])


@pytest.mark.parametrize("name", PRESETS)
def test_preset_validates_with_rclpy_types(name):
    doc = yaml.safe_load((CONFIG / f"{name}.yaml").read_text())
    assert list(doc) == ["/**"]
    flat = flatten(doc["/**"]["ros__parameters"])
    flat.pop("use_sim_time", None)
    by = {p.name: p for p in PARAMS}
    for k, v in flat.items():
        assert k in by, f"{name}.yaml: unknown parameter {k}"
        # rclpy refuses 1 for a double parameter: the file must say 1.0
        assert type(v) is type(by[k].default), f"{name}.yaml: {k}={v!r} is not a {type(by[k].default).__name__}"
        assert v != by[k].default, f"{name}.yaml: {k} repeats the default"
    validate(flat)


def test_synthetic_preset_loads_into_the_node(ros):
    from airloop_ros.loop_node.node import AirLoopNode
    args = ["--ros-args", "--params-file", str(CONFIG / "synthetic.yaml"), "-p", "model.backbone:=tiny",
            "-p", "model.dim:=32", "-p", "model.input_height:=32", "-p", "model.input_width:=32",
            "-p", "model.freeze_stages:=2", "-p", "training.enabled:=false"]   # tiny has 4 stages
    node = ros.add(AirLoopNode(context=ros.context, cli_args=args))
    assert node.engine.p["keyframes.max_interval_s"] == 0.0 and node.engine.p["training.store"] == "features"
    assert node.get_parameter("use_sim_time").value is True


def test_every_parameter_is_documented_and_ranged():
    names = [p.name for p in PARAMS]
    assert len(names) == len(set(names))
    for p in PARAMS:
        assert len(p.description) > 10, p.name
        if isinstance(p.default, (int, float)) and not isinstance(p.default, bool):
            assert p.min is not None and p.max is not None, f"{p.name} has no range"
            assert p.min <= p.default <= p.max, p.name
        if p.choices:
            assert p.default in p.choices


def test_validate_refuses_bad_values():
    assert validate({})["training.method"] == "airloop"
    assert validate({"training.lr": 1})["training.lr"] == 1.0  # int accepted for a float
    with pytest.raises(KeyError, match="no.such"):
        validate({"no.such": 1})
    with pytest.raises(ValueError, match="retrieval.min_similarity"):
        validate({"retrieval.min_similarity": 1.5})
    with pytest.raises(ValueError, match="training.method"):
        validate({"training.method": "bogus"})
    with pytest.raises(TypeError, match="training.enabled"):
        validate({"training.enabled": 1})
    with pytest.raises(TypeError, match="model.dim"):
        validate({"model.dim": 3.5})
    with pytest.raises(TypeError, match="image.topic"):
        validate({"image.topic": 5})
    assert defaults()["state_path"] == ""


def test_a_memory_that_cannot_fit_the_machine_is_refused_with_its_size():
    from airloop_ros.settings import check_memory_fits

    # the case: inside the parameter's range, a 931 GiB relation matrix
    with pytest.raises(ValueError, match=r"training.memory_capacity=1000000 needs a 931.3 GiB relation matrix"):
        validate({"training.memory_capacity": 1000000})
    p = validate({"training.memory_capacity": 20000})   # 0.37 GiB: fits any machine this runs on
    with pytest.raises(ValueError, match="training.memory_max_ram_share=0.5 of this machine's 0.5 GiB"):
        check_memory_fits(p, ram_bytes=2**29)
    check_memory_fits(dict(p, **{"training.memory_max_ram_share": 1.0}), ram_bytes=2**29)
    check_memory_fits(dict(p, **{"training.enabled": False}), ram_bytes=2**20)   # a frozen node has no memory


def test_names_and_learner_defaults_come_from_airloop_core():
    by = {p.name: p for p in PARAMS}
    assert set(by["model.backbone"].choices) == set(BACKBONES)
    assert set(by["training.method"].choices) == set(METHODS)
    assert by["training.store"].choices == STORES and by["training.variant"].choices == VARIANTS
    core = LearnerConfig()
    for p in PARAMS:
        # the node's own BatchNorm default, and the settings the lifelong benchmark tuned
        if p.learner_field and p.name != "model.bn_mode" and p.learner_field not in TUNED:
            assert p.default == getattr(core, p.learner_field), p.name
    cfg = learner_config(validate({"training.method": "rmas", "training.lr": 0.01, "model.bn_mode": "train",
                                   "training.memory_capacity": 50}))
    assert (cfg.method, cfg.lr, cfg.bn_mode, cfg.memory_capacity) == ("rmas", 0.01, "train", 50)
    assert learner_config(defaults()).bn_mode == "frozen"


def test_engine_builds_its_learner_as_learner_config_says():
    from airloop_ros.pipeline.engine import Engine
    p = {"model.backbone": "tiny", "model.dim": 16, "model.input_height": 32, "model.input_width": 32,
         "training.method": "mas", "training.lr": 0.005, "training.triplets_per_step": 2,
         "training.memory_capacity": 40, "training.seed": 7, "autosave_period_s": 0.0}
    eng = Engine(p)
    try:
        assert eng.learner.learner_config == learner_config(eng.p)
    finally:
        eng.stop()


def test_node_loads_the_yaml_and_declares_descriptors(ros):
    from rcl_interfaces.msg import ParameterType
    # The YAML's values (efficientnet) with the tiny backbone on top, as a user would override.
    args = ["--ros-args", "--params-file", str(YAML), "-p", "model.backbone:=tiny", "-p", "model.dim:=32",
            "-p", "model.input_height:=32", "-p", "model.input_width:=32", "-p", "training.enabled:=false",
            "-p", "retrieval.exclude_recent_s:=7.5"]
    from airloop_ros.loop_node.node import AirLoopNode
    node = ros.add(AirLoopNode(context=ros.context, cli_args=args))
    assert node.get_parameter("model.backbone").value == "tiny"
    assert node.get_parameter("retrieval.exclude_recent_s").value == 7.5
    assert node.get_parameter("keyframes.min_rotation_deg").value == 15.0  # from the YAML
    assert node.engine.p["retrieval.exclude_recent_s"] == 7.5
    descs = {d.name: d for d in node.describe_parameters([p.name for p in PARAMS])}
    sim = node.describe_parameters(["retrieval.min_similarity"])[0]
    assert sim.type == ParameterType.PARAMETER_DOUBLE
    assert sim.floating_point_range[0].from_value == -1.0 and sim.floating_point_range[0].to_value == 1.0
    k = descs["retrieval.exclude_recent_keyframes"]
    assert k.integer_range[0].from_value == 0
    assert "One of" in descs["training.method"].description and "needs a restart" in descs["training.method"].description
    assert "Changeable at runtime" in descs["retrieval.min_similarity"].description
    assert all(d.description for d in descs.values())


def test_out_of_range_parameter_is_refused_by_rclpy(ros):
    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.parameter import Parameter

    from airloop_ros.loop_node.node import AirLoopNode
    with pytest.raises(InvalidParameterValueException):
        AirLoopNode(context=ros.context, parameter_overrides=[
            Parameter("model.backbone", value="tiny"), Parameter("retrieval.min_similarity", value=1.5)])
    with pytest.raises(ValueError, match="training.method"):
        AirLoopNode(context=ros.context, parameter_overrides=[
            Parameter("model.backbone", value="tiny"), Parameter("training.method", value="bogus")])


def test_runtime_parameters_change_over_dds_and_the_others_say_they_need_a_restart(ros):
    """ros2 param set, over DDS: a runtime parameter is validated as at start and reaches the engine;
    any other is refused naming the restart."""
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    node = ros.airloop(training__enabled=False)
    probe = ros.probe()

    def set_one(name, value):
        v = (ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value) if isinstance(value, float)
             else ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value))
        return probe.call(SetParameters, "set_parameters", parameters=[ParameterMsg(name=name, value=v)]).results[0]

    r = set_one("retrieval.min_similarity", 0.7)
    assert r.successful, r.reason
    # set on the section objects the parts hold: the worker and the fleet gate read the new value
    assert node.engine.p["retrieval.min_similarity"] == 0.7 == node.engine.worker.retrieval_cfg.min_similarity
    r = set_one("retrieval.min_similarity", 1.5)   # out of its range, as at start
    assert not r.successful and node.engine.p["retrieval.min_similarity"] == 0.7
    r = set_one("verification.shed_queue", 2)
    assert r.successful and node.engine.p["verification.shed_queue"] == 2
    r = set_one("keyframes.min_distance_m", 2.0)
    assert not r.successful and "needs a node restart" in r.reason and "retrieval.min_similarity" in r.reason
    assert node.get_parameter("keyframes.min_distance_m").value != 2.0


def test_yaml_file_is_the_generated_text():
    from airloop_ros.settings import yaml_text
    assert YAML.read_text() == yaml_text(), "regenerate: python -m airloop_ros.settings > airloop_ros/config/airloop.yaml"


def test_training_defaults_are_the_benchmarks_choice():
    """The node's training defaults are AirLoop's settings chosen on the validation split."""
    chosen_file = ROOT / "docs" / "results" / "forgetting_tuning" / "chosen.yaml"
    chosen = yaml.safe_load(chosen_file.read_text())["method_settings"]["airloop"]
    by = {p.learner_field: p for p in PARAMS if p.learner_field}
    by["steps_per_frame"] = next(p for p in PARAMS if p.name == "training.steps_per_keyframe")
    by["lambda_scale"] = next(p for p in PARAMS if p.name == "training.lambda_scale")
    assert set(TUNED) - {"lambda_scale"} <= set(chosen)
    for field in set(TUNED) - {"lambda_scale"}:
        assert by[field].default == chosen[field], field
    assert by["bn_mode"].default == chosen["bn_mode"]
    assert by["method"].default == "airloop"
    # the chosen lambdas (absent: the method's defaults) are the defaults times the node's scale
    assert scaled_lambdas("airloop", by["lambda_scale"].default, chosen["variant"]) == pytest.approx(
        chosen.get("lambdas", scaled_lambdas("airloop", 1.0, chosen["variant"])))


def test_lambda_scale_sets_the_learners_lambdas():
    p = defaults()
    p["training.method"], p["training.variant"] = "airloop", "paper"
    p["training.lambda_scale"] = 1.0
    assert learner_config(p).lambdas == {}          # the method's own defaults
    p["training.lambda_scale"] = 0.5
    assert learner_config(p).lambdas == {"rmas": 50.0, "rkd": 1.0}
    p["training.method"] = "finetune"
    assert learner_config(p).lambdas == {}          # no terms to weigh
    with pytest.raises(ValueError, match="training.lambda_scale"):
        validate({"training.lambda_scale": -1.0})
