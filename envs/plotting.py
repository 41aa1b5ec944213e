"""Headless matplotlib for every figure predkin writes.

matplotlib is imported when :func:`pyplot` is first called, so that the command line and the
environments start without it.
"""


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (machines here have no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
