"""Figures shared by the evaluation commands; every one names its metric and point count."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display needed), imported on use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, dpi: int = 120) -> Path:
    """Lay out `fig`, write it to `path` (its folder made if missing) and close it."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def box_plot(groups: dict[str, Sequence[float]], ylabel: str, title: str, path: Path) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(4.0, 1.3 * len(groups) + 2), 4))
    names = list(groups)
    ax.boxplot([list(groups[n]) for n in names], tick_labels=names, showmeans=True)
    for k, n in enumerate(names, start=1):
        ys = np.asarray(groups[n], dtype=float)
        xs = np.full(len(ys), k) + np.linspace(-0.08, 0.08, max(len(ys), 1))[: len(ys)]
        ax.scatter(xs, ys, s=10, alpha=0.6, color="k")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def success_curve(
    curves: dict[str, Sequence[float]],
    tolerances: np.ndarray,
    xlabel: str,
    title: str,
    path: Path,
    *,
    initials: dict[str, Sequence[float]] | None = None,
    loop_tolerance: float | None = None,
    marks: Sequence[float] | None = None,
) -> Path:
    """Success rate (fraction of episodes whose final error is below each tolerance).

    With `initials` (each episode's starting error) the rate at t counts only the episodes that
    start at or above t and success is final < t; `loop_tolerance` shades the tolerances below
    the one the loop stopped at; `marks` draws dotted lines at the reported tolerances.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for name, finals in curves.items():
        f = np.asarray(finals, dtype=float)
        if initials is None:
            rate = [(f <= t).mean() if len(f) else np.nan for t in tolerances]
        else:
            s = np.asarray(initials[name], dtype=float)
            rate = [(f[s >= t] < t).mean() if (s >= t).any() else np.nan for t in tolerances]
        ax.plot(tolerances, rate, marker=".", label=f"{name} (n={len(f)})")
    for t in marks or ():
        ax.axvline(float(t), color="0.6", linestyle=":", linewidth=0.8)
    if loop_tolerance is not None:
        lo = float(np.min(tolerances))
        if loop_tolerance > lo:
            ax.axvspan(lo, float(loop_tolerance), color="0.85", alpha=0.5, zorder=0)
        ax.axvline(
            float(loop_tolerance),
            color="k",
            linestyle="--",
            linewidth=1.0,
            label=f"loop stopped below {loop_tolerance:g}",
        )
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def learning_curve(
    updates: Sequence[dict], success: Sequence[bool], path: Path, title: str, window: int = 50
) -> Path:
    """An RL run's success rate and mean return against environment steps (one point per
    update; the line is the success over the last `window` real episodes at that point)."""
    plt = pyplot()
    steps = np.array([u["env_steps"] for u in updates], dtype=float)
    ends = np.cumsum([int(u["episodes"]) for u in updates])
    ok = np.asarray(success, dtype=float)
    rolling = [ok[max(0, e - window) : e].mean() if e else np.nan for e in ends]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6, 5.5), sharex=True)
    top.plot(steps, [u["success_rate"] for u in updates], ".", alpha=0.4, label="per update")
    top.plot(steps, rolling, "-", label=f"last {window} episodes")
    top.set_ylabel("success rate (real episodes)")
    top.set_ylim(-0.02, 1.02)
    top.legend()
    bottom.plot(steps, [u["mean_return"] for u in updates], ".-")
    bottom.set_ylabel("mean episode return")
    bottom.set_xlabel("environment steps")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    top.set_title(title)
    return save_figure(fig, path)


def coverage_bars(episodes: Sequence[dict], path: Path, success: float) -> Path:
    """Tissue wrapping: each placement's final coverage (bars, green at or above `success`)
    beside what its inferred goal covers (dots)."""
    plt = pyplot()
    idx = [e["index"] for e in episodes]
    final = [100 * (e.get("final_coverage") or 0.0) for e in episodes]
    goal = [100 * e["goal_coverage"] if "goal_coverage" in e else np.nan for e in episodes]
    ok = ["tab:green" if e["success"] else "tab:red" for e in episodes]
    fig, ax = plt.subplots(figsize=(max(4.0, 0.35 * len(idx) + 1.5), 3.2))
    ax.bar(idx, final, color=ok, label="final coverage")
    ax.plot(idx, goal, "k.", label="the inferred goal's coverage")
    ax.axhline(100 * success, color="0.3", ls="--", lw=1, label=f"success ({100 * success:g} %)")
    ax.set_xlabel("vessel placement")
    ax.set_ylabel("vessel covered (%)")
    ax.set_ylim(0, 102)
    ax.legend(loc="lower right", fontsize=7)
    return save_figure(fig, path)
