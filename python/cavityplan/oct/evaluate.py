"""Moved to :mod:`cavityplan.experiments.oct_real` (a study, not a pipeline stage); run it as
``cavityplan study oct-real``. This module keeps the old import path working.
"""


def __getattr__(name):
    from ..experiments import oct_real

    return getattr(oct_real, name)


if __name__ == "__main__":
    from ..experiments.oct_real import main

    raise SystemExit(main())
