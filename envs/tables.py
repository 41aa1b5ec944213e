"""What the studies' tables share (``predkin compare``, ``predkin train --seeds``, ``predkin sweep``):
the check of a list of seeds, the spread of an objective over seeds, number formatting, and a
CSV of the rows' results only.
"""
from __future__ import annotations

import csv
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from envs.records import atomic_write


def check_seeds(seeds, option: str = "seeds") -> tuple[int, ...]:
    """``seeds`` as a tuple of ints if they are distinct non-negative integers, at least one, else
    ValueError naming ``option``."""
    seeds = tuple(seeds)
    if not seeds or len(set(seeds)) < len(seeds) or any(
            isinstance(s, bool) or not isinstance(s, (int, np.integer)) or s < 0 for s in seeds):
        raise ValueError(f"{option} must be distinct non-negative integers, at least one, got {seeds!r}")
    return tuple(int(s) for s in seeds)


def spread(values: Iterable[float | None]) -> dict:
    """Median, minimum, maximum and quartiles of the values that are not None (NaN counts as None):
    ``{"median", "min", "max", "q1", "q3"}``, each None if no value is."""
    x = np.array([np.nan if v is None else v for v in values], dtype=float)
    if not np.isfinite(x).any():
        return dict.fromkeys(("median", "min", "max", "q1", "q3"))
    return {"median": float(np.nanmedian(x)), "min": float(np.nanmin(x)), "max": float(np.nanmax(x)),
            "q1": float(np.nanpercentile(x, 25)), "q3": float(np.nanpercentile(x, 75))}


def fmt(value, digits: int = 3) -> str:
    """``value`` with ``digits`` decimals, '-' for None."""
    return "-" if value is None else f"{value:.{digits}f}"


def write_csv(path: Path, rows: list[dict], columns: Sequence[str]) -> Path:
    """``rows`` as a CSV of ``columns`` (other keys left out), written atomically -> ``path``. A
    study's table.csv holds what its units computed and nothing of where or when they ran, so the
    same study gives the same file serially and on Ray."""
    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)

    return atomic_write(path, write)
