"""Preview pictures of a simulated dataset: a B-scan montage and the depth maps, per model."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_previews"]


def write_previews(folder, models, results: dict) -> list[Path]:
    """Writes ``<model>-bscans.png`` (central B-scan of each cavity) and ``<model>-depth.png``.

    Parameters
    ----------
    folder : Path
        Output folder (created).
    models : sequence of str
    results : dict
        ``(model, index) -> info`` with ``bscan``, ``depth_map`` and ``extent`` entries, as
        collected by :func:`simulate_dataset`.

    Returns
    -------
    list of Path
        The files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []

    def panels(n, width, height):
        ncol = min(3, n)
        nrow = (n + ncol - 1) // ncol
        return plt.subplots(nrow, ncol, figsize=(width * ncol, height * nrow), squeeze=False, layout="constrained")

    def label(ax, title, ylabel):
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("x (mm)", fontsize=7)
        ax.set_ylabel(ylabel, fontsize=7)
        ax.tick_params(labelsize=6)

    def hide_unused(axes, n):
        for ax in axes.ravel()[n:]:
            ax.axis("off")

    def save(fig, title, path):
        fig.suptitle(title, fontsize=10)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    for name in models:
        items = sorted((k[1], v) for k, v in results.items() if k[0] == name)
        if not items:
            continue
        n = len(items)
        fig, axes = panels(n, 4.6, 3.2)
        for ax, (i, info) in zip(axes.ravel(), items):
            img = info["bscan"].astype(np.float32)
            full = 65535.0 if info["bscan"].dtype == np.uint16 else 255.0
            lat, ax_dz = info["spacing"]
            ext = (0.0, img.shape[1] * lat, img.shape[0] * ax_dz, 0.0)
            ax.imshow(img / full, cmap="gray", vmin=0.0, vmax=1.0, extent=ext, interpolation="antialiased")
            label(ax, f"cavity {i}: tilt {info['tilt_deg']:.0f} deg, depth {info['max_depth_mm']:.2f} mm", "optical depth (mm)")
        hide_unused(axes, n)
        save(fig, f"{name}: central B-scans (16-bit, log-compressed)", folder / f"{name}-bscans.png")

        fig, axes = panels(n, 3.8, 3.4)
        vmax = max(float(info["depth_map"].max()) for _, info in items)
        for ax, (i, info) in zip(axes.ravel(), items):
            x0, x1, y0, y1 = info["extent"]
            im = ax.imshow(info["depth_map"], origin="lower", extent=(x0, x1, y0, y1), cmap="viridis", vmin=-0.05 * vmax, vmax=vmax)
            label(ax, f"cavity {i}: max {info['max_depth_mm']:.2f} mm, D {info['diameter_mm']:.2f} mm", "y (mm)")
        hide_unused(axes, n)
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="depth of cut along v_c (mm)")
        save(fig, f"{name}: true depth of cut (negative: recast rim)", folder / f"{name}-depth.png")
    return written
