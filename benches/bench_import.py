"""Start-up cost: median wall time of `import cavityplan`, `cavityplan --help` and their floors.

    python benches/bench_import.py [--runs 7]

Each case is a fresh interpreter (subprocess); the table gives the median and the minimum over
the runs, and `import numpy` (the floor every case pays) for scale. `+ scipy.optimize` is what
`import cavityplan` cost while planning.py imported scipy.optimize at top level.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time

CASES = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "import numpy": [sys.executable, "-c", "import numpy"],
    "import cavityplan": [sys.executable, "-c", "import cavityplan"],
    "import cavityplan + scipy.optimize": [sys.executable, "-c", "import cavityplan, scipy.optimize"],
    "cavityplan --help": [shutil.which("cavityplan") or "cavityplan", "--help"],
    # What `cavityplan resect` imports before it plans (parser, height maps, planner, models), and
    # every public name of the package (what `import cavityplan` cost before its lazy imports).
    "resect's imports": [
        sys.executable,
        "-c",
        "import cavityplan.cli as c, cavityplan.resection, cavityplan.model; c._resect_parser()",
    ],
    "import cavityplan + every public name": [
        sys.executable,
        "-c",
        "import cavityplan as c; [getattr(c, n) for n in c.__all__]",
    ],
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    times: dict[str, list[float]] = {k: [] for k in CASES}
    for _ in range(args.runs):
        for name, cmd in CASES.items():  # interleaved, so load changes hit every case alike
            t = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            times[name].append(time.perf_counter() - t)
    print(f"load average {os.getloadavg()[0]:.2f}, {args.runs} runs each")
    print(f"{'case':38s} {'median ms':>10s} {'min ms':>8s}")
    for name, ts in times.items():
        print(f"{name:38s} {1e3 * statistics.median(ts):10.0f} {1e3 * min(ts):8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
