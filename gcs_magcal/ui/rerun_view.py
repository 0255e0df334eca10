"""3-D view in rerun (``--rerun``, ``--rerun-save FILE.rrd``).

Entities (time line ``vehicle_time``, seconds from the vehicle's own timestamps):

- ``mag/compass{i}/raw``: the kept raw samples (µT), coloured by compass;
- ``mag/compass{i}/ellipsoid``: the fitted ellipsoid {x : |A (x − b)| = H}, i.e. centre b,
  half-sizes H/λₖ along the eigenvectors of A (A = V diag(λ) Vᵀ, V made a proper rotation);
- ``corrected/compass{i}/samples``: A (x − b)/H on the unit sphere (the seed's Figure 5.39),
  over a unit wire sphere ``corrected/unit_sphere``;
- ``corrected/compass{i}/coverage``: the 80 geodesic sections as a mesh, lit ones coloured;
- ``vehicle/attitude`` and ``vehicle/target``: the body as a box with a nose arrow in NED
  (front-right-down axes), the coach's target as a ghost;
- ``plots/compass{i}/field_ut`` (|corrected field|), ``plots/compass{i}/residual_ut`` and
  ``plots/compass{i}/heading_error_deg``.

Analytics. rerun 0.41 sends usage analytics from the *viewer* unless its config says
``analytics_enabled: false`` (``rerun analytics disable``) or the ``CI`` environment variable is
set (re_analytics ``Pipeline::new``; ``RERUN_ANALYTICS`` is *not* read by this version — checked
on the installed build: with only that set, a viewer still created its analytics session file).
So the viewer is started here as a child process with ``CI=1`` in its environment only. The SDK
side (saving a file, streaming over gRPC) starts no analytics pipeline (also checked: no config
or data file is created).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from gcs_magcal.calibration import Calibration
from gcs_magcal.coach.coverage import NUM_SECTIONS, SECTION_TRIANGLES
from gcs_magcal.fit import FitResult
from gcs_magcal.session.status import LiveStatus

COMPASS_COLOURS = [(230, 80, 60), (60, 140, 230), (90, 200, 90), (220, 180, 40)]
_LIT = (60, 200, 90, 200)
_DARK = (70, 70, 80, 90)


def analytics_off_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """An environment for a rerun child process with analytics off (``CI`` set, see above)."""
    out = dict(os.environ if env is None else env)
    out.setdefault("CI", "1")
    out["RERUN_APP_ONLY"] = "true"
    return out


def can_show_viewer() -> bool:
    """A native viewer window can be opened (a desktop session, not a bare SSH/CI shell)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _viewer_executable() -> str | None:
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
        if exe.exists():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _blueprint():
    """Raw cloud and fit | unit sphere and coverage | vehicle over the time series."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/mag", name="raw samples and fitted ellipsoid (µT)"),
            rrb.Spatial3DView(origin="/corrected", name="corrected, on the unit sphere"),
            rrb.Vertical(
                rrb.Spatial3DView(origin="/vehicle", name="attitude and target (NED)"),
                rrb.TimeSeriesView(origin="/plots", name="|B|, residual, heading ±"),
            ),
        ),
        collapse_panels=True,
    )


def _wait_for_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def _ellipsoid(cal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre, half-sizes and quaternion [x, y, z, w] of {x : |A (x − b)| = H}."""
    lam, V = np.linalg.eigh(cal.matrix)
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    half = cal.field_strength / lam
    R = V
    # Rotation matrix → quaternion (Shepperd), returned xyzw for rerun.
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return cal.offset, half, np.array([x, y, z, w])


class RerunView:
    """Streams the calibration to a rerun viewer or an .rrd file.

    ``save_path``: write there (``--rerun-save``). Otherwise (``--rerun``) spawn a viewer when one
    can be shown, else save to ``gcs_magcal-<UTC time>.rrd`` in the current directory;
    ``message`` then says how to open it. ``headless``: the spawned viewer opens no window (it
    still serves gRPC on its port).
    """

    def __init__(
        self, save_path: str | os.PathLike[str] | None = None, *, spawn: bool | None = None, headless: bool = False
    ):
        import rerun as rr

        self._rr = rr
        self.rec = rr.RecordingStream("gcs_magcal")
        self.viewer: subprocess.Popen[bytes] | None = None
        self.path: Path | None = None
        want_spawn = (save_path is None and can_show_viewer()) if spawn is None else spawn
        exe = _viewer_executable() if want_spawn else None
        if exe is not None:
            port = _free_port()
            self.viewer = subprocess.Popen(
                [exe, "--port", str(port), "--memory-limit", "75%", "--hide-welcome-screen"]
                + (["--headless"] if headless else []),
                env=analytics_off_env(),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
            _wait_for_port(port, timeout_s=15.0)  # as rr.spawn does: connect once it listens
            self.rec.connect_grpc(f"rerun+http://127.0.0.1:{port}/proxy")
            self.message = f"rerun viewer started (port {port})"
        else:
            if save_path is None:
                stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
                save_path = f"gcs_magcal-{stamp}.rrd"
            self.path = Path(save_path)
            self.rec.save(str(self.path))
            self.message = f"rerun recording saved to {self.path}; open it with: rerun {self.path}"
        self._logged: dict[int, tuple[int, object, object]] = {}
        self._logged_masks: dict[int, bytes] = {}  # the autopilot's mask last logged, per compass
        self.rec.send_blueprint(_blueprint())
        self._log_static()

    def _log_static(self) -> None:
        rr, rec = self._rr, self.rec
        rec.log("vehicle", rr.ViewCoordinates.FRD, static=True)
        rec.log(
            "corrected/unit_sphere",
            rr.Ellipsoids3D(half_sizes=[[1.0, 1.0, 1.0]], colors=[(150, 150, 150, 80)], line_radii=0.002),
            static=True,
        )
        tris = SECTION_TRIANGLES / np.linalg.norm(SECTION_TRIANGLES, axis=2, keepdims=True)
        self._mesh_vertices = (tris * 0.99).reshape(-1, 3)
        self._mesh_indices = np.arange(3 * NUM_SECTIONS).reshape(NUM_SECTIONS, 3)

    def _time(self, time_s: float) -> None:
        self.rec.set_time("vehicle_time", duration=float(time_s))

    def log_compass(self, time_s: float, instance: int, kept_ut: np.ndarray, calibration: Calibration | None,
                    mask: np.ndarray, fit_result: FitResult | None = None) -> None:
        """The kept cloud (µT), its correction by ``calibration`` and its coverage ``mask`` (80
        sections), and the fit of one compass (only what changed since the last call: the
        session publishes at its screen rate)."""
        rr, rec = self._rr, self.rec
        self._time(time_s)
        colour = COMPASS_COLOURS[instance % len(COMPASS_COLOURS)]
        base = f"compass{instance}"
        last = self._logged.get(instance)
        unchanged = last is not None and last[0] == len(kept_ut)
        if unchanged and last[1] is calibration and last[2] is fit_result:
            return
        self._logged[instance] = (len(kept_ut), calibration, fit_result)
        kept = kept_ut
        rec.log(f"mag/{base}/raw", rr.Points3D(kept, colors=colour, radii=0.4))
        cal = calibration
        if cal is not None:
            rec.log(
                f"corrected/{base}/samples",
                rr.Points3D(cal.correct(kept) / cal.field_strength, colors=colour, radii=0.008),
            )
            centre, half, quat = _ellipsoid(cal)
            rec.log(
                f"mag/{base}/ellipsoid",
                rr.Ellipsoids3D(
                    centers=[centre],
                    half_sizes=[half],
                    quaternions=[rr.Quaternion(xyzw=quat)],
                    colors=[(*colour, 120)],
                    line_radii=0.15,
                ),
            )
        lit = np.asarray(mask, dtype=bool)
        colours = np.repeat(np.where(lit[:, None], _LIT, _DARK), 3, axis=0).astype(np.uint8)
        rec.log(
            f"corrected/{base}/coverage",
            rr.Mesh3D(vertex_positions=self._mesh_vertices, triangle_indices=self._mesh_indices, vertex_colors=colours),
        )
        if fit_result is not None:
            rec.log(f"plots/{base}/residual_ut", rr.Scalars(float(fit_result.residual_rms)))

    def log_onboard_mask(self, time_s: float, instance: int, mask) -> None:
        """The autopilot's own coverage of one compass (``calibrate --onboard``: ArduPilot's
        MAG_CAL_PROGRESS completion mask, 80 bools), on a shell just outside ours."""
        m = np.asarray(mask, dtype=bool)
        if self._logged_masks.get(instance) == m.tobytes():
            return
        self._logged_masks[instance] = m.tobytes()
        self._time(time_s)
        colours = np.repeat(np.where(m[:, None], _LIT, _DARK), 3, axis=0).astype(np.uint8)
        self.rec.log(
            f"corrected/compass{instance}/onboard_coverage",
            self._rr.Mesh3D(vertex_positions=self._mesh_vertices * 1.03, triangle_indices=self._mesh_indices,
                            vertex_colors=colours),
        )

    def log_field(self, time_s: float, instance: int, field_ut: float) -> None:
        """|B| of the latest sample (corrected with the current estimate), µT."""
        self._time(time_s)
        self.rec.log(f"plots/compass{instance}/field_ut", self._rr.Scalars(float(field_ut)))

    def log_status(self, status: LiveStatus) -> None:
        """|B| and heading uncertainty of every compass, at the snapshot's (vehicle) time."""
        for c in status.compasses:
            if c.field_ut is not None:
                self.log_field(status.elapsed_s, c.instance, c.field_ut)
            if c.heading_error_deg is not None:
                self._time(status.elapsed_s)
                self.rec.log(f"plots/compass{c.instance}/heading_error_deg", self._rr.Scalars(c.heading_error_deg))

    def log_attitude(self, time_s: float, attitude_q, target_q=None) -> None:
        """The vehicle (body → NED quaternion [w, x, y, z]) and the coach's target attitude."""
        self._time(time_s)
        self._log_body("vehicle/attitude", attitude_q, (200, 200, 210))
        if target_q is not None:
            self._log_body("vehicle/target", target_q, (250, 210, 60, 90))

    def _log_body(self, path: str, q, colour) -> None:
        rr, rec = self._rr, self.rec
        w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
        rec.log(path, rr.Transform3D(quaternion=rr.Quaternion(xyzw=[x, y, z, w])))
        rec.log(f"{path}/body", rr.Boxes3D(half_sizes=[[0.5, 0.35, 0.08]], colors=[colour]))
        rec.log(f"{path}/nose", rr.Arrows3D(vectors=[[0.8, 0, 0]], colors=[(230, 60, 60)]))

    def log_field_arrow(self, time_s: float, field_ned_ut) -> None:
        """The expected earth field direction in NED (unit arrow)."""
        self._time(time_s)
        f = np.asarray(field_ned_ut, dtype=float)
        self.rec.log("vehicle/earth_field", self._rr.Arrows3D(vectors=[f / np.linalg.norm(f)], colors=[(90, 160, 250)]))

    # -- as a view of the session's status (start / update / stop, as every view) -------------
    def start(self) -> RerunView:
        return self

    def update(self, status: LiveStatus) -> None:
        """Log one snapshot: each compass's cloud, fit and coverage (and the autopilot's own
        coverage under ``--onboard``), |B| and heading uncertainty, the attitude and target."""
        t = status.elapsed_s
        for c in status.compasses:
            if c.kept_ut is not None:
                self.log_compass(t, c.instance, c.kept_ut, c.calibration, np.asarray(c.own_mask or c.mask), c.fit)
            if c.onboard_mask is not None:
                self.log_onboard_mask(t, c.instance, c.onboard_mask)
        self.log_status(status)
        if status.attitude_q is not None:
            self.log_attitude(t, status.attitude_q, None if status.advice is None else status.advice.target_q)

    def stop(self) -> None:
        self.close()

    def close(self) -> None:
        """Flush and close the recording (the viewer, if spawned, stays open for the user)."""
        with contextlib.suppress(RuntimeError):  # the user closed the viewer: nothing to send to
            self.rec.flush()
        self.rec.disconnect()

    def __enter__(self) -> RerunView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
