"""Moved to :mod:`cavityplan.simulate.synthetic` (test and bench data, not a pipeline stage)."""


def __getattr__(name):
    from ..simulate import synthetic

    return getattr(synthetic, name)
