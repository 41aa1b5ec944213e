"""Headless matplotlib for every figure predkin writes.

Imported inside the plotting functions, so that the command line and the environments start
without matplotlib.
"""


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (machines here have no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
