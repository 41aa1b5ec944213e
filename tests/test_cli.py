"""The simulate and bench commands, end to end through ``agents.cli.main``."""
import json
import re

import numpy as np
import pytest

from agents.cli import main


def test_simulate_writes_every_output(tmp_path):
    out = tmp_path / "sim"
    assert main(["simulate", "--constant", "0.2", "--out", str(out)]) == 0
    for name in ("config.json", "result.json", "trajectory.csv", "trajectory.mot", "trajectory_controls.sto",
                 "trajectory_states.sto", "trajectory_joints.png", "trajectory_excitations.png",
                 "trajectory_lengths.png"):
        assert (out / name).stat().st_size > 0, name
    result = json.loads((out / "result.json").read_text())
    assert result["model"] == "arm28" and result["n_rollouts"] == 1
    assert set(result["constraints"]) >= {"hand_anterior", "elbow_hyperextension"}
    mot = (out / "trajectory.mot").read_text().splitlines()
    assert "inDegrees=yes" in mot and mot[mot.index("endheader") + 1].split("\t") == [
        "time", "r_shoulder_elev", "r_elbow_flex"]
    table = np.loadtxt(out / "trajectory.mot", skiprows=mot.index("endheader") + 2)
    assert table.shape == (201, 3) and table[0, 2] == pytest.approx(20.0)


def test_simulate_reads_its_own_controls_back(tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", "--constant", "0.3", "--model", "arm26", "--out", str(first)]) == 0
    # The .sto of excitations it wrote is a valid input, and so is a CSV.
    assert main(["simulate", "--model", "arm26", "--excitations", str(first / "trajectory_controls.sto"),
                 "--out", str(second)]) == 0
    a = json.loads((first / "result.json").read_text())
    b = json.loads((second / "result.json").read_text())
    assert a["objective_mps"] == pytest.approx(b["objective_mps"], abs=1e-9)
    csv = tmp_path / "exc.csv"
    muscles = ["TRIlong", "TRIlat", "TRImed", "BIClong", "BICshort", "BRA"]
    csv.write_text("time," + ",".join(muscles) + "\n0," + ",".join(["0.3"] * 6) + "\n2," + ",".join(["0.3"] * 6) + "\n")
    assert main(["simulate", "--model", "arm26", "--excitations", str(csv), "--out", str(tmp_path / "c")]) == 0
    c = json.loads((tmp_path / "c" / "result.json").read_text())
    assert c["objective_mps"] == pytest.approx(a["objective_mps"], abs=1e-9)


ARM26 = "time,TRIlong,TRIlat,TRImed,BIClong,BICshort,BRA"


def _rows(*rows: str) -> str:
    return ARM26 + "\n" + "".join(row + "\n" for row in rows)


@pytest.mark.parametrize("name, text, message", [
    ("bad.csv", "time,TRIlong\n0,0.1\n", r"missing \['TRIlat', 'TRImed', 'BIClong', 'BICshort', 'BRA'\]"),
    ("bad.csv", ARM26 + ",Foo\n", r"unknown \['Foo'\]"),
    ("bad.csv", ARM26 + ",BRA\n0,0,0,0,0,0,0,0\n", r"each once; missing \[\], unknown \[\], repeated \['BRA'\]"),
    ("bad.csv", "", r"bad.csv: no column header \(the file is empty\)"),
    ("bad.csv", ARM26 + "\n", "bad.csv: no data rows below the header"),
    ("bad.sto", "controls\nversion=1\nendheader\n", "bad.sto: no column header after 'endheader'"),
    ("bad.sto", "controls\nversion=1\n" + ARM26.replace(",", "\t") + "\n", "bad.sto: no 'endheader' line"),
    ("bad.csv", _rows("0,0,0,0,0,0,x", "2,0,0,0,0,0,0"), r"bad.csv, line 2: non-numeric value"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "2,0,0,nan,0,0,0"), "bad.csv, line 3: NaN or inf in column TRImed"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "2,0,0,0,0"), "bad.csv, line 3: 5 cells, the header has 7 columns"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "1,0,0,0,0,0,0", "1,0,0,0,0,0,0", "2,0,0,0,0,0,0"),
     r"time must increase strictly; 1.0 s follows 1.0 s \(data rows 2 and 3\)"),
    ("bad.csv", _rows("2,0,0,0,0,0,0", "0,0,0,0,0,0,0"), "time must increase strictly"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "1,0,0,0,0,0,0"),
     r"its times 0.0 to 1.0 s do not cover the control times 0.0 to 1.99 s of the 2.0-s task"),
    ("bad.csv", _rows("0,0,0,0,0,0,0", "2,0,0,0,0,1.5,0"),
     r"column BICshort has 1.5 at data row 2; excitations must lie in \[0, 1\]"),
])
def test_simulate_rejects_bad_excitation_files(tmp_path, capsys, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    assert main(["simulate", "--model", "arm26", "--excitations", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err) and err.startswith(f"predkin simulate: error: {path}") and err.count("\n") == 1, err
    assert not (tmp_path / "o" / "result.json").exists()


def test_evaluate_rejects_an_empty_excitation_file(tmp_path, capsys):
    (tmp_path / "empty.csv").write_text("")
    assert main(["evaluate", str(tmp_path / "empty.csv"), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == f"predkin evaluate: error: {tmp_path / 'empty.csv'}: no column header (the file is empty)\n"


def test_simulate_rejects_a_missing_file_and_bad_constant(tmp_path, capsys):
    assert main(["simulate", "--excitations", str(tmp_path / "nope.csv"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["simulate", "--constant", "1.5", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == "predkin simulate: error: --constant must be in [0, 1], got 1.5\n"


def test_bench_writes_its_figures(tmp_path):
    assert main(["bench", "--batch", "4", "--repeats", "1", "--no-opensim", "--out", str(tmp_path)]) == 0
    bench = json.loads((tmp_path / "bench.json").read_text())
    for key in ("engine_rollouts_per_s", "bare_rollouts_per_s", "engine_vs_bare_ratio", "env_steps_per_s",
                "opensim_rollout_s", "speedup_vs_opensim", "cores", "mujoco", "muscle", "thelen_rollouts_per_s", "rigid_rollouts_per_s",
                "compliant_vs_rigid_time_ratio", "engine_vs_bare_ratio_median"):
        assert key in bench, key
    assert np.isfinite(bench["compliant_vs_rigid_time_ratio"]) and bench["compliant_vs_rigid_time_ratio"] > 0
    # Wall-time ratios belong to the benchmark, not to a test on a shared machine: only their form.
    assert bench["engine_rollouts_per_s"] > 0 and np.isfinite(bench["engine_vs_bare_ratio"]) \
        and bench["engine_vs_bare_ratio"] > 0
