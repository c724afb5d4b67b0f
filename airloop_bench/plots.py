"""PNG plots of a run folder (matplotlib, Agg backend: no display needed).

- ``R_<form>.png``: seed-mean R heat map per method (row = after env i, column = env j);
- ``pr_curves.png``: global PR curves of the final model per environment (first seed);
- ``ap_vs_memory.png``: AP against memory size M (memory ablation only).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .config import DISPLAY  # noqa: E402
from .report import ALL_FORMS, _order  # noqa: E402


def _heatmaps(results: dict, form: str, path: Path) -> None:
    mean_R = results["summary"]["mean_R"].get("main", {})
    methods = [m for m in _order(mean_R) if m != "joint" and form in mean_R[m]]
    if not methods:
        return
    envs = results["envs"]
    n = len(methods)
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    mats = {m: np.array([[np.nan if v is None else v for v in row] for row in mean_R[m][form]], dtype=float)
            for m in methods}
    # One colour scale shared by all methods, spanning the values actually present.
    vals = np.concatenate([R[~np.isnan(R)] for R in mats.values()] + [np.zeros(0)])
    lo, hi = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
    hi = hi if hi > lo else lo + 1e-3
    for ax, m in zip(axes.ravel(), methods):
        R = mats[m]
        ax.imshow(R, vmin=lo, vmax=hi, cmap="viridis")
        for i in range(R.shape[0]):
            for j in range(R.shape[1]):
                light = np.isnan(R[i, j]) or R[i, j] < (lo + hi) / 2
                ax.text(j, i, "N/A" if np.isnan(R[i, j]) else f"{R[i, j]:.3f}", ha="center", va="center",
                        color="w" if light else "k", fontsize=7)
        ax.set_xticks(range(len(envs)), envs, rotation=45, fontsize=7)
        ax.set_yticks(range(len(envs)), [f"after {e}" for e in envs], fontsize=7)
        ax.set_title(DISPLAY.get(m, m), fontsize=9)
    fig.suptitle(f"R ({form}), mean over seeds")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pr_curves(results: dict, cells: list[dict], path: Path) -> None:
    main = [c for c in cells if c["ablation"] == "main"]
    if not main:
        return
    first_seed = min(c["seed"] for c in main)
    chosen = {c["method"]: c for c in main if c["seed"] == first_seed}
    envs = results["envs"]
    fig, axes = plt.subplots(1, len(envs), figsize=(4 * len(envs), 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs):
        for m in _order(chosen):
            pr = chosen[m]["pr_final"].get(env)
            if pr:
                ax.plot(pr["recall"], pr["precision"], label=DISPLAY.get(m, m), lw=1)
        ax.set_title(f"{env} (final model, seed {first_seed})", fontsize=9)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _ap_vs_memory(results: dict, path: Path) -> None:
    mem = results.get("memory_ablation") or {}
    if not mem:
        return
    head = results["headline"]
    fig, ax = plt.subplots(figsize=(4.5, 3.4))
    for m in _order(mem):
        sizes = sorted(int(k) for k in mem[m])
        means = [mem[m][str(k)][head]["mean"] for k in sizes]
        stds = [mem[m][str(k)][head]["std"] or 0.0 for k in sizes]
        ax.errorbar(sizes, [np.nan if v is None else v for v in means], yerr=stds, marker="o",
                    capsize=3, label=DISPLAY.get(m, m))
    ax.set_xscale("log")
    ax.set_xlabel("memory size M")
    ax.set_ylabel(f"AP ({head})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_plots(out_dir, results: dict, cells: list[dict]) -> list[str]:
    out = Path(out_dir)
    for form in ALL_FORMS:
        _heatmaps(results, form, out / f"R_{form}.png")
    _pr_curves(results, cells, out / "pr_curves.png")
    _ap_vs_memory(results, out / "ap_vs_memory.png")
    return sorted(p.name for p in out.glob("*.png"))
