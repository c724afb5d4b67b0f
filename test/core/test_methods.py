"""Method registry: the terms, default lambdas and options of each lifelong method."""

from __future__ import annotations

import pytest

from airloop_core.losses import EWC, IFGIR, KD, MAS, RKD, RMAS, SI
from airloop_core.methods import METHODS, REFERENCE_OPTIONS, build_regularizers, method_terms

EXPECTED = {
    "finetune": [],
    "joint": [],
    "ewc": [(EWC, 200.0)],
    "si": [(SI, 0.1)],
    "mas": [(MAS, 100.0)],
    "rmas": [(RMAS, 100.0)],
    "kd": [(KD, 100.0)],
    "rkd": [(RKD, 2.0)],
    "airloop": [(RMAS, 100.0), (RKD, 2.0)],
    "ifgir": [(IFGIR, 2.0)],
}


def test_registry_has_exactly_the_methods():
    assert set(METHODS) == set(EXPECTED)


@pytest.mark.parametrize("method", sorted(EXPECTED))
def test_each_method_builds_its_terms_with_default_lambdas(method):
    regs = build_regularizers(method)
    assert [(type(r), r.weight) for r in regs] == EXPECTED[method]
    assert method_terms(method) == [c.name for c, _ in EXPECTED[method]]
    # fresh objects each call: two learners never share importances
    again = METHODS[method]()
    assert all(a is not b for a, b in zip(regs, again))


def test_lambdas_and_options_override():
    rmas, rkd = build_regularizers("airloop", lambdas={"rmas": 50, "rkd": 0.5},
                                   options={"rmas": {"every": 4, "power": 1}})
    assert rmas.weight == 50.0 and rkd.weight == 0.5
    assert rmas.every == 4 and rmas.power == 1 and rmas.gram == "triplet"


def test_reference_variant_selects_the_reference_forms():
    rmas, rkd = build_regularizers("airloop", variant="reference")
    assert (rmas.gram, rmas.power) == ("batch", 1)
    assert (rkd.gram, rkd.distance_kind) == ("batch", "smooth_l1")
    (mas,) = build_regularizers("mas", variant="reference")
    assert mas.power == REFERENCE_OPTIONS["mas"]["power"] == 1
    (ifgir,) = build_regularizers("ifgir", variant="reference")
    assert ifgir.distance_kind == "smooth_l1"
    # explicit options win over the variant
    (rmas2,) = build_regularizers("rmas", variant="reference", options={"rmas": {"power": 2}})
    assert (rmas2.gram, rmas2.power) == ("batch", 2)
    # the paper variant is the default
    (rmas3,) = build_regularizers("rmas")
    assert (rmas3.gram, rmas3.power) == ("triplet", 2)
    with pytest.raises(ValueError, match="variant"):
        build_regularizers("rmas", variant="code")


def test_unknown_method_and_misplaced_lambda():
    with pytest.raises(KeyError, match="valid methods.*airloop"):
        build_regularizers("airlop")
    with pytest.raises(KeyError, match="rmas"):
        build_regularizers("rkd", lambdas={"rmas": 1.0})
    with pytest.raises(KeyError, match="none"):
        build_regularizers("finetune", lambdas={"rkd": 1.0})
    with pytest.raises(ValueError):
        build_regularizers("rmas", lambdas={"rmas": -1.0})
    with pytest.raises(KeyError):
        method_terms("nope")


def test_scaled_lambdas_scale_every_term_of_the_method():
    from airloop_core.methods import scaled_lambdas
    full = {r.name: r.weight for r in build_regularizers("airloop", variant="reference")}
    assert scaled_lambdas("airloop", 0.1, "reference") == pytest.approx({k: 0.1 * v for k, v in full.items()})
    assert set(scaled_lambdas("ifgir", 2.0)) == {"ifgir"}
    assert scaled_lambdas("finetune", 0.1) == {}
    # the scaled weights are what the method's terms are built with
    regs = build_regularizers("airloop", scaled_lambdas("airloop", 0.1), variant="paper")
    assert {r.name: r.weight for r in regs} == pytest.approx({k: 0.1 * v for k, v in full.items()})
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="lambda scale"):
            scaled_lambdas("airloop", bad)
    with pytest.raises(KeyError, match="unknown lifelong method"):
        scaled_lambdas("bogus", 1.0)
