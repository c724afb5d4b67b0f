"""IFGIR* (upper bound of Chen et al. 2021, as in the AirLoop paper): RKD against every teacher.

    L = 1/(t-1) sum_{s=1}^{t-1} L_RKD(theta, theta^(s))

one frozen teacher per previous environment (the model at the end of each),
same Gram/distance options and lambda default (2) as :class:`.rkd.RKD`.
Each step runs one teacher forward per previous environment.
"""

from __future__ import annotations

from .rkd import RKD


class IFGIR(RKD):
    name = "ifgir"
    keep_all = True
