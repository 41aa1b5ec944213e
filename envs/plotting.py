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


def save_figure(fig, path, dpi: int):
    """Write ``fig`` to ``path`` (format from its suffix) through a temporary file renamed over it, so
    that a reader never sees half a PNG, then close it."""
    from envs.records import atomic_write

    plt = pyplot()
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi))
    finally:
        plt.close(fig)
    return path
