"""``envs.tables``: the seeds check, the spread over seeds, number formatting, the results-only CSV."""
import csv

import numpy as np
import pytest

from envs.tables import check_seeds, fmt, spread, write_csv


def test_seeds_are_distinct_non_negative_integers():
    assert check_seeds([2, np.int64(0)]) == (2, 0) and all(type(s) is int for s in check_seeds([np.int64(1)]))
    for seeds in ((), (1, 1), (-1,), (True,), (0.5,)):
        with pytest.raises(ValueError, match="--seeds must be distinct non-negative integers, at least one"):
            check_seeds(seeds, "--seeds")


def test_spread_leaves_out_missing_values():
    assert spread([3.0, None, 1.0, float("nan"), 2.0]) == {"median": 2.0, "min": 1.0, "max": 3.0, "q1": 1.5, "q3": 2.5}
    assert spread([None, float("nan")]) == dict.fromkeys(("median", "min", "max", "q1", "q3"))
    assert fmt(None) == "-" and fmt(1.23456) == "1.235" and fmt(2.0, 1) == "2.0"


def test_the_csv_holds_its_columns_only(tmp_path):
    path = write_csv(tmp_path / "t.csv", [{"a": 1, "b": None, "wall_s": 9.0}, {"a": 2}], ("a", "b"))
    with open(path) as f:
        assert list(csv.reader(f)) == [["a", "b"], ["1", ""], ["2", ""]]
    assert [p.name for p in tmp_path.iterdir()] == ["t.csv"]  # no temporary file left
