"""Speed of OCT reconstruction: a 300 x 300 x 120 stack (cols x rows x B-scans) to a segmented cavity.

Times, in one process, the whole ``reconstruct`` (robust detector, outlier removal, smoothing,
robust plane fit, segmentation) and its parts, and the paper's argmax for comparison; prints
seconds per stack and ns per A-scan (column). Target: under 2 s on 2 cores.

    python benches/bench_reconstruct.py [--repeat 3] [--write benches/results/reconstruct.md [--overwrite]]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from cavityplan.experiments.provenance import provenance, write_markdown
from cavityplan.oct import Scan, ScanMeta, detect_surfaces, reconstruct
from cavityplan.simulate.synthetic import synthetic_stack


def best_of(fn, repeat):
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        o = fn()
        dt = time.perf_counter() - t
        if dt < best:
            best, out = dt, o
    return best, out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--write", metavar="PATH", help="also write the lines printed, stamped with host, load and commit, to PATH (markdown)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --write file")
    a = p.parse_args()
    record = provenance()
    lines: list[str] = []

    def emit(line: str) -> None:
        print(line)
        lines.append(line)
    d = synthetic_stack(n_bscans=120, rows=300, cols=300, seed=0, lateral_mm=0.0075, axial_mm=0.0035, bscan_mm=0.02, surface_row=90.0, depth_mm=0.3, radius_mm=0.8)
    m = d["meta"]
    meta = ScanMeta(
        lateral_spacing_mm=m["lateral_spacing_mm"],
        axial_spacing_mm=m["axial_spacing_mm"],
        bscan_spacing_mm=m["bscan_spacing_mm"],
        origin_mm=np.asarray(m["origin_mm"], dtype=float),
        refractive_index=1.0,
        incident_vector=None,
        center_mm=None,
        labels={},
    )
    scan = Scan(images=d["images"], meta=meta, path=None)
    n_ascans = d["images"].shape[0] * d["images"].shape[2]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    emit(f"stack {d['images'].shape} (B-scans, rows, cols), {os.cpu_count()} cores, load average {load:.1f}")
    reconstruct(scan)  # warm-up (imports, first-touch)
    t_rec, rec = best_of(lambda: reconstruct(scan), a.repeat)
    e = np.abs(rec.height_map - d["true_z"]) * 1000
    emit(f"reconstruct (robust) : {t_rec:.3f} s  ({t_rec / n_ascans * 1e9:,.0f} ns per A-scan)  parts: " + ", ".join(f"{k} {v:.3f}" for k, v in rec.timings.items()))
    emit(f"  height error vs truth: median {np.nanmedian(e):.2f} um, p95 {np.nanpercentile(e, 95):.2f} um; cavity cells {int(rec.cavity_mask.sum())}")
    t_det, _ = best_of(lambda: detect_surfaces(scan.images), a.repeat)
    t_arg, _ = best_of(lambda: detect_surfaces(scan.images, "argmax"), a.repeat)
    t_rec_a, _ = best_of(lambda: reconstruct(scan, "argmax"), a.repeat)
    emit(f"detect_surfaces robust: {t_det:.3f} s   argmax (paper): {t_arg:.3f} s   ratio robust/argmax {t_det / t_arg:.2f}")
    emit(f"reconstruct (argmax) : {t_rec_a:.3f} s")
    emit(f"target < 2 s: {'met' if t_rec < 2.0 else 'NOT met'}")
    if a.write:
        body = "```text\n" + "\n".join(lines) + "\n```\n"
        write_markdown(a.write, "OCT reconstruction speed (benches/bench_reconstruct.py)", body, record, overwrite=a.overwrite)


if __name__ == "__main__":
    main()
