from fractions import Fraction

import pytest

from airloop_bench.config import BenchConfig, parse_lambda


def test_lambdas_term_wide_then_method_specific():
    cfg = BenchConfig(synth=0, lambdas={"rmas": 50.0, "airloop.rmas": 10.0, "rkd": 3.0})
    cfg.validate()
    assert cfg.method_lambdas("rmas") == {"rmas": 50.0}
    assert cfg.method_lambdas("airloop") == {"rmas": 10.0, "rkd": 3.0}
    assert cfg.method_lambdas("finetune") == {}
    assert cfg.fingerprint("airloop", 1000) != BenchConfig(synth=0).fingerprint("airloop", 1000)
    assert cfg.fingerprint("finetune", 1000) == BenchConfig(synth=0).fingerprint("finetune", 1000)


def test_bad_lambdas_and_methods():
    with pytest.raises(KeyError, match="not a term"):
        BenchConfig(synth=0, lambdas={"finetune.rmas": 1.0}).validate()
    with pytest.raises(KeyError, match="valid methods"):
        BenchConfig(synth=0, methods=("nope",)).validate()
    with pytest.raises(ValueError, match="TERM=VALUE"):
        parse_lambda("rmas")
    assert parse_lambda("airloop.rkd=1.5") == ("airloop.rkd", 1.5)


def test_rate_and_inputs():
    assert BenchConfig(synth=0).rate() == Fraction(1, 8)
    assert BenchConfig(synth=0, steps_per_frame=0.5).rate() == Fraction(1, 2)
    with pytest.raises(ValueError, match="exactly one input"):
        BenchConfig(synth=0, bag="x").validate()


def test_schedule_and_split_options_checked():
    import pytest

    from airloop_bench.config import BenchConfig

    for bad, match in (({"epochs": 0}, "epochs"), ({"epochs": 1.5}, "epochs"), ({"jobs": 0}, "jobs"),
                       ({"evaluate": "train"}, "evaluate"), ({"evaluate": "val"}, "validation")):
        with pytest.raises(ValueError, match=match):
            BenchConfig(synth=0, **bad).validate()
    base = BenchConfig(synth=0)
    # options at their defaults leave the fingerprint alone (older cell files stay valid) ...
    assert BenchConfig(synth=0, epochs=1, validation=False, evaluate="test", jobs=4, margin=1.0).fingerprint(
        "finetune", 10) == base.fingerprint("finetune", 10)
    # ... and every other value changes it
    fps = {BenchConfig(synth=0, **kw).fingerprint("finetune", 10)
           for kw in ({}, {"epochs": 3}, {"validation": True}, {"validation": True, "evaluate": "val"},
                      {"margin": 0.2})}
    assert len(fps) == 5
    assert BenchConfig(synth=0, margin=0.2).learner_config("finetune", 10, 0).margin == 0.2


def test_method_settings_give_each_method_its_own_schedule():
    import pytest

    from airloop_bench.config import BenchConfig

    cfg = BenchConfig(synth=0, lr=0.002, method_settings={"airloop": {"lr": 0.01, "variant": "reference",
                                                                      "lambdas": {"rkd": 0.5}}})
    cfg.validate()
    a = cfg.learner_config("airloop", 100, 0)   # the global config's own learner ...
    assert a.lr == 0.002
    own = cfg.for_method("airloop")             # ... and the one an airloop cell runs with
    assert own.lr == 0.01 and own.variant == "reference" and own.method_lambdas("airloop") == {"rkd": 0.5}
    assert cfg.for_method("finetune") is cfg
    # a cell's fingerprint is that of the settings it runs with
    plain = BenchConfig(synth=0, lr=0.01, variant="reference", lambdas={"rkd": 0.5})
    assert cfg.fingerprint("airloop", 100) == plain.fingerprint("airloop", 100)
    assert cfg.fingerprint("finetune", 100) == BenchConfig(synth=0, lr=0.002).fingerprint("finetune", 100)
    for bad, match in (({"nope": {"lr": 1}}, "unknown method"), ({"airloop": {"backbone": "tiny"}}, "per method"),
                       ({"airloop": {"epochs": 0}}, "epochs")):
        with pytest.raises((KeyError, ValueError), match=match):
            BenchConfig(synth=0, method_settings=bad).validate()
