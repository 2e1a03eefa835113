"""Figures of ``cavityplan reproduce`` (matplotlib, Agg backend, PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLORS = {1: "tab:red", 3: "tab:green", 6: "tab:purple"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def regression_figure(ds, model: str, fits: dict, path, *, train=(1, 3, 5), test=(2, 4, 6)) -> Path:
    """The paper's appendix plot: (s, d) tuples of the training and the test cavities with the fitted curves."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    have = set(ds.indices(model))
    s_max = float(ds.s[ds.model == model].max()) if np.any(ds.model == model) else 1.0
    grid = np.linspace(0.0, s_max, 300)
    for ax, idx, title in ((axes[0], train, "training cavities"), (axes[1], test, "test cavities")):
        idx = [i for i in idx if i in have]
        if idx:
            s, d, _ = ds.select(model, idx)
            ax.scatter(s, d, s=3, alpha=0.35, color="tab:blue", label=f"tuples (cavities {', '.join(map(str, idx))})")
        for h, m in sorted(fits.items()):
            ax.plot(grid, m(grid), color=COLORS.get(h, None), lw=1.8, label=f"H = {h}")
        ax.set_title(f"{model}: {title}")
        ax.set_xlabel("distance to laser centre s (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("depth of cut d (mm)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def cavity_figure(model, rec, score: dict, path, *, roi_radius: float = 1.0) -> Path:
    """Predicted (H = 1) vs measured cavity of one test cavity on the laser plane, and their radial profiles."""
    from .. import laser_plane

    plt = _plt()
    pc = rec.processed
    uw = laser_plane(pc.center, pc.direction).to_plane(pc.points)
    vmax = max(float(np.max(pc.depth)), float(np.max(model(np.array([0.0])))))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    t = np.linspace(0, 2 * np.pi, 200)
    sc = axes[0].scatter(uw[:, 0], uw[:, 1], c=pc.depth, s=2, cmap="viridis", vmin=0, vmax=vmax)
    axes[0].set_title(f"measured: {rec.model} #{rec.index}")
    g = np.linspace(-roi_radius, roi_radius, 201)
    U, W = np.meshgrid(g, g)
    D = model(np.hypot(U, W).ravel()).reshape(U.shape)
    D[np.hypot(U, W) > roi_radius] = np.nan
    axes[1].imshow(D, origin="lower", extent=(g[0], g[-1], g[0], g[-1]), cmap="viridis", vmin=0, vmax=vmax)
    axes[1].set_title("predicted (fitted H = 1)")
    for ax in axes[:2]:
        ax.plot(roi_radius * np.cos(t), roi_radius * np.sin(t), "w--", lw=1)
        ax.set_aspect("equal")
        ax.set_xlabel("u on the laser plane (mm)")
        ax.set_ylabel("w (mm)")
        ax.set_xlim(-1.1 * roi_radius, 1.1 * roi_radius)
        ax.set_ylim(-1.1 * roi_radius, 1.1 * roi_radius)
    fig.colorbar(sc, ax=axes[:2], label="depth of cut (mm)", shrink=0.85)
    s = np.linspace(0, roi_radius, 200)
    axes[2].scatter(pc.s, pc.depth, s=2, alpha=0.3, label="measured points")
    axes[2].plot(s, model(s), "r", lw=2, label="predicted f(s)")
    line = f"dice {100 * score['dice']:.1f} %, under {100 * score['undercut']:.1f} %, over {100 * score['overcut']:.1f} %"
    if "truth" in score:
        line += f"\nvs truth: dice {100 * score['truth']['prediction']['dice']:.1f} %"
    axes[2].set_title(line, fontsize=9)
    axes[2].set_xlabel("s (mm)")
    axes[2].set_ylabel("d (mm)")
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=8)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def planner_figure(model, name: str, records: list, pre_points, path, *, n_cases: int = 2) -> Path:
    """Planner alignment before/after: target cavity vs the cavity at the start and at the solution.

    Shows the ``n_cases`` cases with the largest start error; each panel is a slice
    |y| < 0.1 mm through the surface: target points q*, the cavity at the start X0 and
    at the planner's X.
    """
    from .. import predict_cavity

    plt = _plt()
    recs = sorted(records, key=lambda r: -float(np.linalg.norm(np.asarray(r["x0"]) - np.asarray(r["x_gt"]))))[:n_cases]
    fig, axes = plt.subplots(1, len(recs), figsize=(6 * len(recs), 3.8), squeeze=False)
    pre = np.asarray(pre_points, float)
    band = np.abs(pre[:, 1]) < 0.1
    order = np.argsort(pre[band, 0])
    for ax, r in zip(axes[0], recs):
        xs = {k: np.asarray(r[k], float) for k in ("x_gt", "x0", "x")}
        for key, style, ms, label in (("x0", "C1o", 3, "start X0"), ("x", "C2o", 5, "planned X"), ("x_gt", "k.", 3, "target q* = FK(X_gt)")):
            q = predict_cavity(pre[band], xs[key][:3], xs[key][3:], model).points[order]
            ax.plot(q[:, 0], q[:, 2], style, ms=ms, mfc="none" if key != "x_gt" else None, label=label)
        ok = "success" if r["success"] else "failure"
        ax.set_title(f"{name}: theta_gt {tuple(r['theta_gt'])}, offset {tuple(r['offset'])} deg, {ok} (|dX| {r['error']:.1e})", fontsize=8)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)
