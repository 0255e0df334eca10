"""The rerun view: an .rrd written and read back with the expected entities; analytics kept off."""

import contextlib
import subprocess

import numpy as np
import rerun as rr
from test_coverage_tumbles import FIELD_NED_UT, TRUTH, distort, tumble

from gcs_magcal import fit
from gcs_magcal.coach.coverage import CoverageMap
from gcs_magcal.session.status import LiveStatus, compass_status
from gcs_magcal.ui import rerun_view
from gcs_magcal.ui.rerun_view import RerunView, analytics_off_env, can_show_viewer

EXPECTED = {
    "/mag/compass0/raw",
    "/mag/compass0/ellipsoid",
    "/mag/compass1/raw",
    "/corrected/unit_sphere",
    "/corrected/compass0/samples",
    "/corrected/compass0/coverage",
    "/vehicle/attitude",
    "/vehicle/attitude/body",
    "/vehicle/target",
    "/vehicle/earth_field",
    "/plots/compass0/field_ut",
    "/plots/compass0/residual_ut",
    "/plots/compass1/heading_error_deg",
}


def test_rrd_written_and_read_back(tmp_path):
    path = tmp_path / "session.rrd"
    att = tumble("full", seconds=6)
    with RerunView(path, spawn=False) as view:
        assert view.viewer is None and view.path == path
        assert f"rerun {path}" in view.message
        for i in (0, 1):
            cov = CoverageMap()
            cov.extend(distort(att, np.random.default_rng(i)))
            fr = fit(cov.kept_ut, field_strength=TRUTH.field_strength)
            cov.recentre(fr.calibration)
            for t in (0.5, 1.0):
                view.log_compass(t, i, cov.kept_ut, cov.calibration, cov.mask, fr)
                view.log_field(t, i, 48.0)
            view.log_status(LiveStatus("collect", (compass_status(i, cov, fr, field_ut=48.1),), elapsed_s=1.5))
        view.log_attitude(1.0, att[-1], att[0])
        view.log_field_arrow(1.0, FIELD_NED_UT)
    chunks = list(rr.chunk.RrdReader(path).stream())
    paths = {c.entity_path for c in chunks}
    assert paths >= EXPECTED, EXPECTED - paths
    assert any("vehicle_time" in c.timeline_names for c in chunks if c.entity_path == "/mag/compass0/raw")
    assert rr.chunk.RrdReader(path).blueprints()  # the layout travels with the file


def test_the_fitted_ellipsoid_is_the_calibrations():
    # |A (x − b)| = H: half-sizes H/λ along A's eigenvectors, centred on b.
    centre, half, quat_xyzw = rerun_view._ellipsoid(TRUTH)
    x, y, z, w = quat_xyzw
    R = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    surface = centre + (R @ np.diag(half) @ np.eye(3)).T  # the three semi-axis tips
    assert np.allclose(np.linalg.norm(TRUTH.correct(surface), axis=1), TRUTH.field_strength)
    assert np.allclose(centre, TRUTH.offset)


def test_viewer_environment_has_analytics_off(monkeypatch):
    env = analytics_off_env({"PATH": "/usr/bin"})
    assert env["CI"] and env["PATH"] == "/usr/bin"
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(rerun_view.sys, "platform", "linux")
    assert not can_show_viewer()
    monkeypatch.setenv("DISPLAY", ":0")
    assert can_show_viewer()


def test_without_a_display_rerun_falls_back_to_a_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rerun_view, "can_show_viewer", lambda: False)
    view = RerunView()
    view.close()
    assert view.viewer is None and view.path.suffix == ".rrd" and (tmp_path / view.path).exists()
    assert "open it with: rerun" in view.message


def test_a_spawned_viewer_runs_with_analytics_off(tmp_path, monkeypatch):
    """With analytics on, a starting viewer writes ~/.local/share/rerun/analytics/<session>.json
    (seen with CI unset); the viewer spawned here must not. (Without a GPU the viewer may exit
    soon after starting; its analytics would have been set up by then.)"""
    monkeypatch.setenv("HOME", str(tmp_path))
    for var in ("CI", "XDG_CONFIG_HOME", "XDG_DATA_HOME"):
        monkeypatch.delenv(var, raising=False)
    seen_env = []
    real_popen = subprocess.Popen

    def spy(*args, **kwargs):
        seen_env.append(kwargs["env"])
        return real_popen(*args, **kwargs)

    monkeypatch.setattr(rerun_view.subprocess, "Popen", spy)
    view = RerunView(spawn=True, headless=True)
    try:
        assert view.viewer is not None and view.path is None
        assert seen_env[0]["CI"] == "1"
        view.log_field(0.0, 0, 48.0)
        view.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            view.viewer.wait(timeout=3.0)
    finally:
        if view.viewer.poll() is None:
            view.viewer.terminate()
        view.viewer.wait(timeout=10)
    assert not (tmp_path / ".local" / "share" / "rerun" / "analytics").exists()
