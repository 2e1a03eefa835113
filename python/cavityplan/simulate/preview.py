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
    for name in models:
        items = sorted((k[1], v) for k, v in results.items() if k[0] == name)
        if not items:
            continue
        n = len(items)
        ncol = min(3, n)
        nrow = (n + ncol - 1) // ncol
        fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.2 * nrow), squeeze=False, layout="constrained")
        for ax, (i, info) in zip(axes.ravel(), items):
            img = info["bscan"].astype(np.float32)
            full = 65535.0 if info["bscan"].dtype == np.uint16 else 255.0
            lat, ax_dz = info["spacing"]
            ext = (0.0, img.shape[1] * lat, img.shape[0] * ax_dz, 0.0)
            ax.imshow(img / full, cmap="gray", vmin=0.0, vmax=1.0, extent=ext, interpolation="antialiased")
            ax.set_title(f"cavity {i}: tilt {info['tilt_deg']:.0f} deg, depth {info['max_depth_mm']:.2f} mm", fontsize=8)
            ax.set_xlabel("x (mm)", fontsize=7)
            ax.set_ylabel("optical depth (mm)", fontsize=7)
            ax.tick_params(labelsize=6)
        for ax in axes.ravel()[n:]:
            ax.axis("off")
        fig.suptitle(f"{name}: central B-scans (16-bit, log-compressed)", fontsize=10)
        p = folder / f"{name}-bscans.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

        fig, axes = plt.subplots(nrow, ncol, figsize=(3.8 * ncol, 3.4 * nrow), squeeze=False, layout="constrained")
        vmax = max(float(info["depth_map"].max()) for _, info in items)
        for ax, (i, info) in zip(axes.ravel(), items):
            x0, x1, y0, y1 = info["extent"]
            im = ax.imshow(info["depth_map"], origin="lower", extent=(x0, x1, y0, y1), cmap="viridis", vmin=-0.05 * vmax, vmax=vmax)
            ax.set_title(f"cavity {i}: max {info['max_depth_mm']:.2f} mm, D {info['diameter_mm']:.2f} mm", fontsize=8)
            ax.set_xlabel("x (mm)", fontsize=7)
            ax.set_ylabel("y (mm)", fontsize=7)
            ax.tick_params(labelsize=6)
        for ax in axes.ravel()[n:]:
            ax.axis("off")
        fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label="depth of cut along v_c (mm)")
        fig.suptitle(f"{name}: true depth of cut (negative: recast rim)", fontsize=10)
        p = folder / f"{name}-depth.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written
