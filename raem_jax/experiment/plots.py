"""The run's plots (docs/method.md#outputs), drawn with matplotlib's Agg backend and written atomically as PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .rundir import atomic_write

__all__ = ["plot_environment", "plot_risk", "plot_uncertainty", "plot_w2_steps"]


def _figure(*args, **kwargs):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt, plt.subplots(*args, **kwargs)


def _save(plt, fig, path) -> None:
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight"))
    plt.close(fig)


def plot_risk(path, alpha, mu, d_hat, *, eps: float, title: str = "") -> None:
    """Risk along the path against the true clearance: alpha_k, the map's mu_k and d_hat_k per waypoint.

    **Arguments:**

    - ``path``: the PNG to write.
    - ``alpha``: AV@R risk per waypoint (K,).
    - ``mu``: distance to the AV@R-closest Gaussian per waypoint (K,).
    - ``d_hat``: the exact clearance per waypoint (K,).
    - ``eps``: the AV@R level (for the legend).
    - ``title``: the figure title.
    """
    plt, (fig, ax) = _figure(figsize=(6, 3.2))
    k = np.arange(len(d_hat))
    finite = lambda x: np.where(np.isfinite(x), x, np.nan)
    ax.plot(k, d_hat, "k-o", label=r"true clearance $\hat d_k$")
    ax.plot(k, finite(np.asarray(mu, float)), "b-s", label=r"map: $\|\mu_{i^*} - p_k\|$")
    ax.plot(k, finite(np.asarray(alpha, float)), "r-^", label=rf"map: $\alpha_k$ = AV@R$_{{{eps}}}$")
    ax.set_xlabel("waypoint k")
    ax.set_ylabel("distance [m]")
    ax.set_xticks(k)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    _save(plt, fig, path)


def plot_environment(path, means, obstacle, mask, waypoints, views, *, title: str = "") -> None:
    """The masked environment from above: obstacle Gaussians, the mask M(p), the path, the chosen views.

    **Arguments:**

    - ``path``: the PNG to write.
    - ``means``: Gaussian centers (N, 3) of the active Gaussians.
    - ``obstacle``: bool (N,), the obstacle Gaussians (floor left out).
    - ``mask``: bool (N,), M(p) (all False for none).
    - ``waypoints``: the path (K, 3).
    - ``views``: list of (position (3,), forward (3,), stage) of the captured views.
    - ``title``: the figure title.
    """
    plt, (fig, ax) = _figure(figsize=(5.5, 5.5))
    m = np.asarray(means, float)
    obstacle, mask = np.asarray(obstacle, bool), np.asarray(mask, bool)
    ax.scatter(m[~obstacle, 0], m[~obstacle, 1], s=0.5, c="0.85", label="floor", rasterized=True)
    ax.scatter(m[obstacle & ~mask, 0], m[obstacle & ~mask, 1], s=0.5, c="0.45", label="obstacle Gaussians", rasterized=True)
    ax.scatter(m[mask, 0], m[mask, 1], s=3, c="red", label=f"masked M(p): {int(mask.sum())}")
    w = np.asarray(waypoints, float)
    ax.plot(w[:, 0], w[:, 1], "g-o", ms=4, label="path")
    colors = {0: "black", 1: "tab:blue", 2: "tab:orange"}
    for i, (pos, fwd, stage) in enumerate(views):
        f = np.asarray(fwd, float)[:2]
        f = 0.3 * f / max(np.linalg.norm(f), 1e-9)
        ax.annotate("", xy=(pos[0] + f[0], pos[1] + f[1]), xytext=(pos[0], pos[1]),
                    arrowprops=dict(arrowstyle="->", color=colors.get(stage, "k")))
        ax.text(pos[0], pos[1], str(i), fontsize=7, color=colors.get(stage, "k"))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=7, loc="upper right", markerscale=3)
    ax.set_title(title + "\nviews: black initial, blue stage 1, orange stage 2", fontsize=9)
    _save(plt, fig, path)


def plot_uncertainty(path, before, after, rgb, *, title: str = "") -> None:
    """The uncertainty image of a chosen view before and after capturing it, beside its RGB.

    **Arguments:**

    - ``path``: the PNG to write.
    - ``before``: uncertainty image (H, W) on the map and H_train before the capture.
    - ``after``: the same after the capture and the fit.
    - ``rgb``: the captured RGB (H, W, 3) uint8.
    - ``title``: the figure title.
    """
    plt, (fig, axes) = _figure(1, 3, figsize=(9, 3.2))
    before, after = np.asarray(before, float), np.asarray(after, float)
    vmax = max(float(np.max(before)), float(np.max(after)), 1e-12)
    axes[0].imshow(rgb)
    axes[0].set_title("captured RGB", fontsize=9)
    im = axes[1].imshow(before, vmin=0, vmax=vmax, cmap="magma")
    axes[1].set_title(f"uncertainty before (sum {before.sum():.3g})", fontsize=9)
    axes[2].imshow(after, vmin=0, vmax=vmax, cmap="magma")
    axes[2].set_title(f"after (sum {after.sum():.3g})", fontsize=9)
    for a in axes:
        a.set_axis_off()
    fig.colorbar(im, ax=axes[1:], shrink=0.8)
    fig.suptitle(title, fontsize=9)
    _save(plt, fig, path)


def plot_w2_steps(path, steps, w2_mean, stages, *, title: str = "") -> None:
    """Mean W2 over the path after each step, coloured by stage.

    **Arguments:**

    - ``path``: the PNG to write.
    - ``steps``: step indices.
    - ``w2_mean``: mean W2 after each step.
    - ``stages``: the stage of each step (0 initial, 1, 2).
    - ``title``: the figure title.
    """
    plt, (fig, ax) = _figure(figsize=(6, 3))
    steps, w2 = np.asarray(steps), np.asarray(w2_mean, float)
    ax.plot(steps, np.where(np.isfinite(w2), w2, np.nan), "k-", lw=1)
    for s, c in ((0, "black"), (1, "tab:blue"), (2, "tab:orange")):
        sel = np.asarray(stages) == s
        ax.plot(steps[sel], w2[sel], "o", c=c, label=["initial", "stage 1", "stage 2"][s])
    ax.set_xlabel("step")
    ax.set_ylabel("mean W2 [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=9)
    _save(plt, fig, path)
