"""Moved to :mod:`cavityplan.experiments.oct_robustness` (a study, not a pipeline stage); run it as
``cavityplan study oct-robustness``. This module keeps the old import path working.
"""


def __getattr__(name):
    from ..experiments import oct_robustness

    return getattr(oct_robustness, name)


if __name__ == "__main__":
    from ..experiments.oct_robustness import main

    raise SystemExit(main())
