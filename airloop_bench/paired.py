"""Every method's per-seed difference to a reference method (Finetune), paired by seed.

For one ablation, a method m other than the reference, a measure (a
recall@100%precision form of R, or recall@1) and a metric (AP/ACC/BWT/FWT of
``summary.summarize``; AP and ACC only when either side is joint training):

    d_s = metric(m, seed s) - metric(reference, seed s)   over the seeds s both ran

and its mean and Student-t 95 % interval, from
``airloop_core.metrics.paired.paired_difference``. A seed where either value is
N/A is left out and counted in ``skipped``. With fewer than 2 usable seeds the
interval is None (N/A); with none, the mean is None too. The seeds only one
side ran are listed, never paired.
"""

from __future__ import annotations

import math

from airloop_core.metrics.paired import paired_difference

from .summary import JOINT_METRICS, METRICS

REFERENCE = "finetune"


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _difference(a: list, b: list) -> dict:
    nan = float("nan")
    pd = paired_difference([nan if v is None else v for v in a], [nan if v is None else v for v in b])
    return {"mean": _finite(pd.mean), "low": _finite(pd.low), "high": _finite(pd.high), "n": pd.n,
            "skipped": pd.skipped, "excludes_zero": pd.excludes_zero}


def paired_to_reference(groups: dict, measures, reference: str = REFERENCE) -> dict:
    """``{ablation: {method: {'seeds', 'only_method', 'only_reference', measure: {metric: diff}}}}``.

    ``groups`` maps ``(ablation, method)`` to ``(cell, summaries)`` pairs, ``summaries`` being
    ``{measure: summarize(...)}`` of that cell; ``measures`` gives the order. A measure is paired
    when every common-seed cell of both methods has it. ``diff`` is ``{'mean', 'low', 'high',
    'n', 'skipped', 'excludes_zero'}`` (None where not computable). Ablations without the
    reference method are left out.
    """
    out: dict = {}
    for (abl, method), items in sorted(groups.items()):
        ref_items = groups.get((abl, reference))
        if method == reference or ref_items is None:
            continue
        mine = {c["seed"]: (c, s) for c, s in items}
        ref = {c["seed"]: (c, s) for c, s in ref_items}
        common = sorted(set(mine) & set(ref))
        entry: dict = {"seeds": common, "only_method": sorted(set(mine) - set(ref)),
                       "only_reference": sorted(set(ref) - set(mine))}
        joint = any(mine[s][0].get("joint", False) or ref[s][0].get("joint", False) for s in common)
        for measure in measures:
            if not common or not all(measure in mine[s][1] and measure in ref[s][1] for s in common):
                continue
            entry[measure] = {
                metric: _difference([mine[s][1][measure][metric] for s in common],
                                    [ref[s][1][measure][metric] for s in common])
                for metric in (JOINT_METRICS if joint else METRICS)}
        out.setdefault(abl, {})[method] = entry
    return out
