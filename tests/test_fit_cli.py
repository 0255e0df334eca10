"""`gcs-magcal fit FILE.csv`: reads the CSV, prints the report, refuses unusable files by exit code."""

import json
from pathlib import Path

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


def test_damaged_csv_is_refused_not_a_traceback(tmp_path, capsys):
    """A flipped byte that is no longer UTF-8, or a stray quote that swallows the rest of the file
    into one cell (found by benchmarks/fuzz_replay.py): one clear error, exit INPUT."""
    x, _ = _sphere(4)
    good = _write(tmp_path / "ok.csv", x)
    text = Path(good).read_bytes()
    binary = tmp_path / "flipped.csv"
    binary.write_bytes(text[:200] + b"\xb5" + text[201:])
    row = text.index(b"\n", 200) + 1  # a quote opening a cell: the csv module reads on to the next quote
    quoted = tmp_path / "quoted.csv"
    quoted.write_bytes(text[:row] + b'"' + text[row:] * 5)
    for path, words in ((binary, "not UTF-8"), (quoted, "not a readable CSV")):
        assert main(["fit", str(path)]) == ExitCode.INPUT
        err = capsys.readouterr().err
        assert err.startswith("error: ") and words in err and "Traceback" not in err


# -- the unit: from the header, an option, or a warning ---------------------------------------

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
HMC = RECORDINGS / "hmc5883l-full-sphere-slice.csv"  # real HMC5883L, gauss, header t_s,x_gauss,…


def _fit_json(capsys, *args):
    assert main(["fit", *map(str, args), "--json"]) == ExitCode.OK
    captured = capsys.readouterr()
    return json.loads(captured.out), captured.err


def test_real_gauss_file_is_read_as_gauss_from_its_header(capsys):
    rep, err = _fit_json(capsys, HMC)
    assert rep["unit"] == "gauss" and rep["scale_to_ut"] == 100.0
    assert 50.0 < rep["field_strength_ut"] < 56.0  # not 0.53 µT: the header said gauss
    assert rep["warnings"] == [] and err == ""
    main(["fit", str(HMC)])
    out = capsys.readouterr().out
    assert "unit: gauss (from the header: x_gauss, y_gauss, z_gauss)" in out and "warning" not in out


def test_the_same_field_in_every_stated_unit(tmp_path, capsys):
    gauss = np.loadtxt(HMC, delimiter=",", skiprows=5, usecols=(1, 2, 3))
    reference, _ = _fit_json(capsys, HMC)
    cases = [("mx_mG,my_mG,mz_mG", gauss * 1e3, ()), ("x_uT,y_uT,z_uT", gauss * 100, ()),
             ("mag_x (nT),mag_y (nT),mag_z (nT)", gauss * 1e5, ()),
             ("x_counts,y_counts,z_counts", np.round(gauss * 1090), ("--lsb-per-gauss", 1090)),
             ("x,y,z", np.round(gauss * 1090), ("--lsb-per-gauss", 1090)),
             ("x,y,z", gauss * 1e3, ("--unit", "mG"))]
    for header, values, extra in cases:
        path = _write(tmp_path / "u.csv", values, header=header)
        rep, _ = _fit_json(capsys, path, *extra)
        assert np.allclose(rep["offset_ut"], reference["offset_ut"], atol=1e-3), header
        assert abs(rep["field_strength_ut"] - reference["field_strength_ut"]) < 1e-3, header


def test_unknown_unit_with_a_field_not_earth_like_is_said_with_the_scale_to_use(tmp_path, capsys):
    gauss = np.loadtxt(HMC, delimiter=",", skiprows=5, usecols=(1, 2, 3))
    path = _write(tmp_path / "g.csv", gauss, header="x,y,z")
    assert main(["fit", path]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "unit: not stated; the values are taken as µT" in out
    assert "not an Earth-like 20–70 µT" in out and "--scale 100" in out
    rep, err = _fit_json(capsys, path)
    assert rep["unit"] is None and "--scale 100" in rep["warnings"][0] and "--scale 100" in err
    # milligauss taken as µT is 10× too strong: 0.1 is suggested
    path = _write(tmp_path / "mg.csv", gauss * 1e3, header="x,y,z")
    rep, _ = _fit_json(capsys, path)
    assert "--scale 0.1" in rep["warnings"][0]
    # an Earth-like field in unstated units says nothing
    path = _write(tmp_path / "ut.csv", gauss * 100, header="x,y,z")
    rep, _ = _fit_json(capsys, path)
    assert rep["warnings"] == []


def test_counts_without_a_sensitivity_and_mixed_units_are_refused(tmp_path, capsys):
    gauss = np.loadtxt(HMC, delimiter=",", skiprows=5, usecols=(1, 2, 3))
    path = _write(tmp_path / "c.csv", np.round(gauss * 1090), header="x_counts,y_counts,z_counts")
    assert main(["fit", path]) == ExitCode.INPUT
    assert "--lsb-per-gauss" in capsys.readouterr().err
    path = _write(tmp_path / "m.csv", gauss, header="x_gauss,y_mG,z_gauss")
    assert main(["fit", path]) == ExitCode.INPUT
    err = capsys.readouterr().err
    assert "different units" in err and "y_mG (mG)" in err


def test_an_explicit_scale_overrides_the_header(tmp_path, capsys):
    rep, _ = _fit_json(capsys, HMC, "--scale", 1)  # the pilot insists: the gauss values as µT
    assert rep["scale_to_ut"] == 1.0 and rep["field_strength_ut"] < 1.0
    assert "check the unit" in rep["warnings"][0]
