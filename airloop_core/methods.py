"""Registry of lifelong-learning methods: name -> factory of regularizers.

    METHODS[name](lambdas=None, options=None, variant='paper') -> list[Regularizer]

``lambdas`` overrides weights by regularizer name (e.g. ``{'rmas': 50}``);
``options`` passes constructor keywords by regularizer name (e.g.
``{'rmas': {'gram': 'batch', 'power': 1}}``). A key that names no term of
the method raises KeyError listing the method's terms.

============  ==========================================  ===================
method        terms added to the triplet loss             default lambdas
============  ==========================================  ===================
finetune      none                                        -
joint         none (the *caller* interleaves the stream)  -
ewc           EWC quadratic penalty                       200
si            SI quadratic penalty                        0.1
mas           MAS quadratic penalty                       100
rmas          RMAS quadratic penalty (AirLoop w/o RKD)    100
kd            KD on descriptors                           100
rkd           RKD (AirLoop w/o RMAS)                      2
airloop       RMAS + RKD (paper eq. 12)                   100, 2
ifgir         RKD against all previous teachers (IFGIR*)  2
============  ==========================================  ===================

``joint`` trains exactly like ``finetune``; what makes it the upper bound is
that its data stream mixes all environments (the reference shuffles 8-frame
chunks of every environment): the caller must feed such a stream, typically
within a single environment (one memory buffer).

``variant='reference'`` switches every term to the authors' code where it
differs from the paper (``REFERENCE_OPTIONS``: batch cosine matrix, |grad|,
smooth-L1 RKD); explicit ``options`` override the variant's.
"""

from __future__ import annotations

import math
from typing import Callable

from .losses import EWC, IFGIR, KD, MAS, RKD, RMAS, SI, Regularizer

# name -> (regularizer classes in order)
_TERMS: dict[str, tuple[type[Regularizer], ...]] = {
    "finetune": (),
    "joint": (),
    "ewc": (EWC,),
    "si": (SI,),
    "mas": (MAS,),
    "rmas": (RMAS,),
    "kd": (KD,),
    "rkd": (RKD,),
    "airloop": (RMAS, RKD),
    "ifgir": (IFGIR,),
}

VARIANTS = ("paper", "reference")

REFERENCE_OPTIONS: dict[str, dict] = {
    "rmas": {"gram": "batch", "power": 1},
    "mas": {"power": 1},
    "rkd": {"gram": "batch", "distance": "smooth_l1"},
    "ifgir": {"gram": "batch", "distance": "smooth_l1"},
}


def _factory(method: str) -> Callable[..., list[Regularizer]]:
    classes = _TERMS[method]

    def build(lambdas: dict | None = None, options: dict | None = None,
              variant: str = "paper") -> list[Regularizer]:
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        names = [c.name for c in classes]
        lambdas = dict(lambdas or {})
        options = dict(options or {})
        for what, given in (("lambdas", lambdas), ("options", options)):
            unknown = sorted(set(given) - set(names))
            if unknown:
                raise KeyError(f"{what} for {unknown} do not apply to method {method!r}; "
                               f"its terms are {names or 'none'}")
        regs = []
        for cls in classes:
            kw = dict(REFERENCE_OPTIONS.get(cls.name, {})) if variant == "reference" else {}
            kw.update(options.get(cls.name, {}))
            if cls.name in lambdas:
                kw["weight"] = lambdas[cls.name]
            regs.append(cls(**kw))
        return regs

    build.__name__ = f"build_{method}"
    build.__doc__ = f"Regularizers of method {method!r}: {[c.name for c in classes] or 'none'}."
    return build


METHODS: dict[str, Callable[..., list[Regularizer]]] = {m: _factory(m) for m in _TERMS}


def build_regularizers(method: str, lambdas: dict | None = None, options: dict | None = None,
                       variant: str = "paper") -> list[Regularizer]:
    """``METHODS[method](lambdas, options, variant)`` with a KeyError listing the valid names."""
    if method not in METHODS:
        raise KeyError(f"unknown lifelong method {method!r}; valid methods: {sorted(METHODS)}")
    return METHODS[method](lambdas, options, variant)


def scaled_lambdas(method: str, scale: float, variant: str = "paper") -> dict[str, float]:
    """Every term's default weight times ``scale``, by term name (``{}`` for a method without terms).

    The one home of "lambdas x scale": the validation search (``bench/tune_lifelong.py``) and the
    node's ``training.lambda_scale`` both use it.
    """
    scale = float(scale)
    if not math.isfinite(scale) or scale < 0:
        raise ValueError(f"lambda scale must be finite and >= 0, got {scale!r}")
    return {reg.name: reg.weight * scale for reg in build_regularizers(method, variant=variant)}


def method_terms(method: str) -> list[str]:
    """Names of the regularizers a method adds (e.g. ['rmas', 'rkd'])."""
    if method not in _TERMS:
        raise KeyError(f"unknown lifelong method {method!r}; valid methods: {sorted(METHODS)}")
    return [c.name for c in _TERMS[method]]
