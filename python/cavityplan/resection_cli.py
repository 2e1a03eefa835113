"""Subcommands of multi-shot resection in the simulator: ``simulate-resection``, ``fire``, ``score``.

Registered by :func:`add_parsers` from :func:`cavityplan.cli.build_parser`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ._options import SEED


def _setting(text: str) -> tuple[int, str]:
    """--setting I=NAME."""
    i, sep, name = text.partition("=")
    try:
        idx = int(i)
    except ValueError:
        idx = -1
    if not sep or idx < 0 or not name:
        raise argparse.ArgumentTypeError(f"expected I=NAME (a plan model index and a simulator setting), got {text!r}")
    return idx, name


def _simulate_resection(args: argparse.Namespace) -> int:
    """Writes a seeded set of resection cases (surface, target, floor, case.json, figure)."""
    from .simulate.resection_cases import simulate_resection

    out = simulate_resection(args.out, seed=args.seed, quick=args.quick, overwrite=args.overwrite, progress=not args.no_progress)
    manifest = json.loads((out / "cases.json").read_text(encoding="utf-8"))
    print(f"wrote {len(manifest['cases'])} cases to {out} in {simulate_resection.last_run['seconds']:.1f} s (cases.json, NN-<kind>/)")
    for c in manifest["cases"]:
        case = json.loads((out / c["path"] / "case.json").read_text(encoding="utf-8"))
        print(f"  {c['path']:14s} {case['tissue']:10s} target {case['target_mm3']:6.2f} mm^3  {case['description']}")
    return 0


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def _fire(args: argparse.Namespace) -> int:
    """Fires a resection plan in the simulator and writes the surface after it."""
    from .heightmap import HeightMap
    from .simulate.heightmap_scan import render_height_map_scan
    from .simulate.multishot import Phantom, fire_plan, resolve_tissue

    out = Path(args.out)
    for name, p in (("--surface", Path(args.surface)), ("PLAN", Path(args.plan))):
        if _same_file(out, p):
            raise ValueError(f"--out: {out} is the input {name}; write the result elsewhere")
    if out.suffix != ".npz":
        raise ValueError(f"--out: {out}: a height-map file must end in .npz")
    if out.exists() and not args.overwrite:
        raise FileExistsError(f"--out: {out} exists; not overwriting (use --overwrite)")
    smap = {}
    for i, name in args.setting or []:
        if i in smap:
            raise ValueError(f"--setting: model {i} given twice")
        smap[i] = name
    surface = HeightMap.load(args.surface)
    tissue = resolve_tissue(args.tissue, "--tissue")
    phantom = None
    if args.phantom_seed is not None:
        x0, _, y0, _ = surface.extent
        phantom = Phantom(tissue, args.phantom_seed, (x0, x0 + surface.dx * (surface.x.size - 1), y0, y0 + surface.dx * (surface.y.size - 1)), surface.dx)
    res = fire_plan(args.plan, surface, seed=args.seed, phantom=phantom, setting_map=smap, tissue=tissue, progress=not args.no_progress)
    res.post.save(out, overwrite=args.overwrite)
    summary = {
        "shots": len(res.shots),
        "cut": sum(r["cut"] for r in res.shots),
        "clipped": sum(r["clipped"] for r in res.shots),
        "settings": sorted({r["setting"] for r in res.shots}),
        "removed_mm3": round(sum(r["removed_mm3"] for r in res.shots), 6),
        "raised_mm3": round(sum(r["raised_mm3"] for r in res.shots), 6),
        "seconds": round(res.seconds, 3),
        "post": str(out),
    }
    if args.scan:
        scan = render_height_map_scan(res.post, args.scan, tissue=tissue, seed=args.seed, overwrite=args.overwrite, reference=surface, progress=not args.no_progress)
        summary["scan"] = str(scan)
        summary["scan_seconds"] = round(render_height_map_scan.last_run["seconds"], 3)
    print(json.dumps(summary, indent=1))
    return 0


def _score(args: argparse.Namespace) -> int:
    """Prints the resection metrics of shared/spec/resection.md as JSON."""
    from .heightmap import resection_metrics

    m = resection_metrics(args.pre, args.post, args.target, args.floor)
    print(json.dumps(m.to_dict(), indent=1))
    return 0


def add_parsers(sub) -> None:
    """Adds ``simulate-resection``, ``fire`` and ``score`` to the subparsers ``sub``."""
    sr = sub.add_parser(
        "simulate-resection",
        help="write seeded resection cases (surface, target, floor) in the format of shared/spec/resection.md",
        description="Writes one folder per case kind (pocket, bowl, trench, l-shape, skim, well, protected, vessel) "
        "with surface.npz, target.npz, floor.npz (where the kind has one), case.json and figure.png, and cases.json.",
    )
    sr.add_argument("out", help="output folder (new or empty; see --overwrite)")
    sr.add_argument("--seed", type=SEED, default=0, help="random seed (default 0); same seed, same files")
    sr.add_argument("--quick", action="store_true", help="4 x 4 mm fields at 0.04 mm instead of 6 x 6 mm at 0.02 mm")
    sr.add_argument("--overwrite", action="store_true", help="replace a set of cases previously written into OUT")
    sr.add_argument("--no-progress", action="store_true", help="no progress bar")
    sr.set_defaults(func=_simulate_resection)
    f = sub.add_parser(
        "fire",
        help="fire a resection plan in the simulator: the surface after it (and optionally its OCT scan)",
        description="Fires the plan's shots in order on the surface with the simulator's physics. Plan model i maps "
        "to the simulator setting of its name (or of its file's stem minus -H<h>); --setting I=NAME overrides.",
    )
    f.add_argument("plan", metavar="PLAN.json", help="resection plan (shared/spec/resection.md)")
    f.add_argument("--surface", required=True, metavar="S.npz", help="the surface the plan starts from (height-map .npz)")
    f.add_argument("--tissue", required=True, help="phantom tissue: agar-0.5%%, agar-1.5%% or agar-2.5%% (the %% may be left out)")
    f.add_argument("--seed", type=SEED, required=True, help="seed of the shots' variation (and of the phantom, unless --phantom-seed)")
    f.add_argument("--phantom-seed", type=SEED, default=None, help="seed of the phantom's threshold field: keep it fixed over the rounds of a closed loop")
    f.add_argument("--out", required=True, metavar="POST.npz", help="the surface after the plan (height-map .npz)")
    f.add_argument("--scan", metavar="DIR", help="also render the OCT scan of the result into DIR (cavityplan reconstruct reads it)")
    f.add_argument("--setting", type=_setting, action="append", metavar="I=NAME", help="fire plan model I with simulator setting NAME (repeatable)")
    f.add_argument("--overwrite", action="store_true", help="replace an existing POST.npz (and a scan previously rendered into DIR)")
    f.add_argument("--no-progress", action="store_true", help="no progress bars")
    f.set_defaults(func=_fire)
    sc = sub.add_parser("score", help="resection metrics (dice, over/undercut, floor violation) as JSON", description=_score.__doc__)
    sc.add_argument("pre", metavar="PRE.npz", help="surface before (height-map .npz or reconstruction.npz)")
    sc.add_argument("post", metavar="POST.npz", help="surface after")
    sc.add_argument("target", metavar="TARGET.npz", help="wanted final surface")
    sc.add_argument("--floor", metavar="F.npz", default=None, help="no-go floor (NaN where none)")
    sc.set_defaults(func=_score)
