"""The report's plots (matplotlib, PNG): W2 per column and scene, risk along the path, W2 against views."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .._checks import atomic_write
from .tables import as_float, mean_ci

__all__ = ["plot_points", "plot_risk", "plot_views"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path) -> None:
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight"))
    plt.close(fig)


def _grid(plt, n, w=4.2, h=3.2):
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(w * cols, h * rows), squeeze=False, layout="constrained")
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n])


def _legend(fig, axes) -> None:
    """One legend for the figure, below the panels: every line's label once, in the order drawn."""
    seen = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(label, handle)
    if seen:
        fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncol=min(len(seen), 5), fontsize=7)


def plot_points(path: Path, runs, scenes, columns, title: str) -> None:
    """W2 mean per column per scene: one point per seed, the mean with its 95 % interval."""
    plt = _plt()
    fig, axes = _grid(plt, len(scenes))
    for ax, scene in zip(axes, scenes):
        for i, col in enumerate(columns):
            v = [as_float(r.metrics.w2_mean) for r in runs if r.scene == scene and r.column == col]
            if not v:
                continue
            ax.plot(np.full(len(v), i), v, "o", color="0.6", ms=4)
            s = mean_ci(v)
            ax.errorbar([i + 0.15], [s["mean"]], yerr=[[s["ci"] or 0], [s["ci"] or 0]], fmt="s", color="C0", ms=5, capsize=3)
        ax.set_xticks(range(len(columns)), columns, rotation=60, ha="right", fontsize=7)
        ax.set_title(scene, fontsize=9)
        ax.set_ylabel("W2 mean [m]")
    fig.suptitle(title, fontsize=10)
    _save(plt, fig, path)


def plot_risk(path: Path, runs, scene, columns) -> None:
    """alpha_k along the path per column (mean over seeds) against the true clearance d_hat_k."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    d_hat = None
    for i, col in enumerate(columns):
        sel = [r for r in runs if r.scene == scene and r.column == col and r.metrics.alpha]
        if not sel:
            continue
        alpha = np.mean([[as_float(a) for a in r.metrics.alpha] for r in sel], axis=0)
        ax.plot(range(len(alpha)), alpha, "o-", ms=3, color=f"C{i % 10}", label=f"{col} ({len(sel)} seeds)")
        d_hat = d_hat if d_hat is not None else [as_float(d) for d in (sel[0].metrics.d_hat or [])]
    if d_hat:
        ax.plot(range(len(d_hat)), d_hat, "k--", lw=2, label="true clearance d_hat")
    ax.set_xlabel("waypoint k")
    ax.set_ylabel("alpha_k (AV@R) [m]")
    ax.set_title(f"{scene}: risk along the path", fontsize=9)
    ax.legend(fontsize=7)
    _save(plt, fig, path)


def plot_views(path: Path, runs, scenes, columns) -> None:
    """Mean W2 after each step against the number of captured views, per column (mean over seeds)."""
    plt = _plt()
    fig, axes = _grid(plt, len(scenes))
    for ax, scene in zip(axes, scenes):
        for i, col in enumerate(columns):
            sel = [r for r in runs if r.scene == scene and r.column == col and r.metrics.w2_mean_per_step]
            if not sel:
                continue
            curves = {}
            for r in sel:
                steps = [as_float(w) for w in r.metrics.w2_mean_per_step]
                first = int(r.metrics.views or len(steps)) - len(steps) + 1  # views after step 0
                for k, w in enumerate(steps):
                    curves.setdefault(first + k, []).append(w)
            xs = sorted(curves)
            ax.plot(xs, [np.mean(curves[x]) for x in xs], "o-", ms=3, color=f"C{i % 10}", label=col)
        ax.set_title(scene, fontsize=9)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.set_xlabel("views")
        ax.set_ylabel("W2 mean [m]")
    _legend(fig, axes)
    _save(plt, fig, path)


def plot_scale_views(path: Path, rows) -> None:
    """The scale study's mean W2 after each step, one panel per resolution, a line per column."""
    plt = _plt()
    resolutions = sorted({r["resolution"] for r in rows})
    color = {c: f"C{i % 10}" for i, c in enumerate(dict.fromkeys(r["column"] for r in rows))}  # one per column, every panel
    fig, axes = _grid(plt, len(resolutions))
    for ax, res in zip(axes, resolutions):
        for r in (x for x in rows if x["resolution"] == res):
            if r["per_view"]:
                ax.plot(range(len(r["per_view"])), r["per_view"], "o-", ms=3, color=color[r["column"]], label=r["column"])
        ax.set_title(f"{res[0]} x {res[1]}", fontsize=9)
        ax.set_xlabel("step (0: initial view)")
        ax.set_ylabel("W2 mean [m]")
    _legend(fig, axes)
    _save(plt, fig, path)
