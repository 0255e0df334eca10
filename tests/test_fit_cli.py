"""`gcs-magcal fit FILE.csv`: reads the CSV, prints the report, refuses unusable files by exit code."""

import json

import numpy as np

from gcs_magcal.cli import main
from gcs_magcal.errors import ExitCode
from gcs_magcal.fit import synthetic as syn


def _write(path, x, header="x,y,z", delimiter=","):
    np.savetxt(path, x, delimiter=delimiter, header=header, comments="")
    return str(path)


def _sphere(seed=0, n=500):
    rng = np.random.default_rng(seed)
    d, b = syn.random_distortion(rng, 50.0)
    return syn.samples(rng, syn.body_directions(rng, n), d, b, 0.4), b


def test_fit_json_report(tmp_path, capsys):
    x, b = _sphere()
    path = _write(tmp_path / "s.csv", x)
    assert main(["fit", path, "--json", "--field-strength", "48.5"]) == ExitCode.OK
    rep = json.loads(capsys.readouterr().out)
    assert rep["model"] == "full" and rep["method"] == "ml"
    assert np.allclose(rep["offset_ut"], b, atol=0.2)
    assert rep["field_strength_ut"] == 48.5
    assert rep["samples"] == 500 and rep["inliers"] >= 495
    assert len(rep["offset_std_ut"]) == 3 and rep["heading_error_deg"] > 0


def test_fit_text_report_with_named_columns_and_scale(tmp_path, capsys):
    x, b = _sphere(1)
    table = np.column_stack([np.arange(len(x)) * 0.01, x / 100.0])  # t, then gauss
    path = _write(tmp_path / "g.csv", table, header="t_s;mx;my;mz", delimiter=";")
    assert main(["fit", path, "--scale", "100", "--method", "als"]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "method als, model full" in out
    off = [float(v) for v in out.split("offset b (µT):")[1].split("±")[0].split()]
    assert np.allclose(off, b, atol=0.3)


def test_headerless_three_columns(tmp_path, capsys):
    x, _ = _sphere(2)
    path = tmp_path / "raw.txt"
    np.savetxt(path, x)
    assert main(["fit", str(path), "--json"]) == ExitCode.OK
    assert json.loads(capsys.readouterr().out)["samples"] == len(x)


def test_unmoved_file_is_refused_with_the_missing_directions(tmp_path, capsys):
    rng = np.random.default_rng(3)
    x = np.array([15.0, 2.0, 42.0]) + rng.normal(scale=0.15, size=(800, 3))
    path = _write(tmp_path / "still.csv", x)
    assert main(["fit", path]) == ExitCode.INPUT
    err = capsys.readouterr().err
    assert "point the same way" in err and "-Z / up" in err and "try:" in err


def test_unreadable_and_ambiguous_files(tmp_path, capsys):
    assert main(["fit", str(tmp_path / "missing.csv")]) == ExitCode.INPUT
    path = _write(tmp_path / "wide.csv", np.ones((20, 5)), header="a,b,c,d,e")
    assert main(["fit", path]) == ExitCode.INPUT
    assert "--columns" in capsys.readouterr().err
