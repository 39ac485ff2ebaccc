"""`hil patients` and `hil patient simulate` as a user runs them."""
import csv
import io
import subprocess
import sys

import pytest

from tools.cli import main

HIL = [sys.executable, "-m", "tools.cli"]


def run(*args):
    return subprocess.run(HIL + list(args), capture_output=True, text=True, timeout=60)


def test_patients_prints_the_table():
    out = run("patients")
    assert out.returncode == 0
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 14 and "nominal" in lines[-1]


def test_simulate_writes_one_row_per_second_from_the_drug_free_state(capsys):
    assert main(["patient", "simulate", "--patient", "13", "--rate", "50", "--duration", "300"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert {"t_s", "rate_mg_min", "cp_ug_ml", "ce_ug_ml", "bis"} <= set(rows[0])
    assert [int(r["t_s"]) for r in rows] == list(range(301))
    assert float(rows[0]["cp_ug_ml"]) == 0 and float(rows[0]["bis"]) == pytest.approx(93.1)
    assert float(rows[-1]["bis"]) < 50


def test_rates_file_is_piecewise_constant(tmp_path, capsys):
    rates = tmp_path / "rates.csv"
    rates.write_text("t_s,rate_mg_min\n0,50\n60,0\n")
    assert main(["patient", "simulate", "--patient", "1", "--rates", str(rates), "--duration", "120"]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert float(rows[59]["rate_mg_min"]) == 50 and float(rows[60]["rate_mg_min"]) == 0
    cp = [float(r["cp_ug_ml"]) for r in rows]
    assert cp[60] == max(cp)  # Cp peaks when the infusion stops


def test_same_seed_same_bytes_different_seed_differs():
    args = ["patient", "simulate", "--patient", "9", "--rate", "30", "--duration", "600",
            "--noise", "--disturbance", "realistic", "--seed"]
    a, b, c = run(*args, "5"), run(*args, "5"), run(*args, "6")
    assert a.returncode == 0 and a.stdout == b.stdout and a.stdout != c.stdout


@pytest.mark.parametrize("args, message", [
    (["--patient", "14", "--rate", "1"], "unknown patient 14"),
    (["--patient", "1", "--rate", "-1"], "--rate"),
    (["--patient", "1", "--rate", "1", "--disturbance", "nope"], "unknown disturbance"),
    (["--patient", "1", "--rate", "1", "--noise"], "--seed"),
    (["--patient", "1", "--rates", "/nonexistent.csv"], "cannot read rates file"),
])
def test_bad_arguments_get_one_error_line_and_status_2(args, message):
    out = run("patient", "simulate", "--duration", "10", *args)
    assert out.returncode == 2 and out.stdout == ""
    assert message in out.stderr and len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("content", ["time,rate\n0,1\n", "t_s,rate_mg_min\n0,abc\n",
                                     "t_s,rate_mg_min\n0,-3\n", "t_s,rate_mg_min\n10,1\n5,2\n"])
def test_malformed_rates_file_is_refused(tmp_path, content):
    path = tmp_path / "rates.csv"
    path.write_text(content)
    out = run("patient", "simulate", "--patient", "1", "--rates", str(path), "--duration", "10")
    assert out.returncode == 2 and str(path) in out.stderr and len(out.stderr.strip().splitlines()) == 1
