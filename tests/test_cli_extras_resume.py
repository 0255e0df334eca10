"""``--resume`` of a resumed session loses nothing: the chain of earlier tlogs is re-read.

Three sessions against the same simulated vehicle (same seed, so the same compasses), each
stopped by Ctrl-C (a KeyboardInterrupt from the screen, as a real Ctrl-C arrives) after a few
seconds of vehicle time. Session 2 resumes session 1; session 3 resumes session 2 and must start
with the samples of *both* — every session's tlog keeps only its own frames, so without the
chain session 3 would start with about half of what session 2 had. The chain file is also
checked on its own: a sessions folder moved as a whole still resumes, and a missing earlier tlog
is one clear error before anything connects.
"""

import io
import json
import re
import shutil
from pathlib import Path

import pytest

from gcs_magcal.cli import main
from gcs_magcal.errors import ExitCode
from gcs_magcal.session.machine import SessionConfig
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.session.store import CHAIN_NAME, TLOG_NAME, ResumeError, resume_chain, write_chain
from gcs_magcal.sim import SimVehicle


class CtrlCAfter:
    """A view that presses Ctrl-C once ``vehicle_s`` of live vehicle time has passed."""

    def __init__(self, vehicle_s: float) -> None:
        self.vehicle_s = vehicle_s

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def update(self, status) -> None:
        if status.elapsed_s >= self.vehicle_s:
            raise KeyboardInterrupt


def session(sessions: Path, resume: Path | None, stop_after_s: float):
    said = io.StringIO()
    with SimVehicle("ardupilot", seed=6, motion="tumble", speed=4.0) as sim:
        options = LiveOptions(url=f"tcp:127.0.0.1:{sim.listen_tcp()}", config=SessionConfig(), resume=resume,
                              sessions_dir=sessions)
        runner = SessionRunner(options, out=said, views=[CtrlCAfter(stop_after_s)])
        result = runner.run()
    assert result.exit_code == ExitCode.INTERRUPTED, said.getvalue()[-2000:]
    samples = {i: t.n_samples for i, t in runner.session.tracks.items()}
    found = re.search(r"resumed (\d+) samples", said.getvalue())
    return result, samples, int(found.group(1)) if found else 0


def test_resume_of_a_resume_keeps_every_session(tmp_path):
    sessions = tmp_path / "sessions"
    first, n1, _ = session(sessions, None, 3.0)
    second, n2, resumed2 = session(sessions, first.tlog, 3.0)
    assert resumed2 >= 0.95 * sum(n1.values())  # session 1's samples, re-read
    assert sum(n2.values()) > resumed2 + 100  # … plus its own
    third, n3, resumed3 = session(sessions, second.tlog, 0.0)
    # session 3 starts with sessions 1 and 2: at least what session 2 ended with
    for index, count in n2.items():
        assert n3[index] >= 0.95 * count, (index, n3, n2)
    assert resumed3 >= 0.95 * sum(n2.values()) > resumed2 + 100
    assert third.report["resumed_from"] == str(second.tlog)
    assert third.report["resumed_chain"] == [str(first.tlog), str(second.tlog)]
    assert second.report["resumed_chain"] == [str(first.tlog)]
    assert resume_chain(third.tlog) == [first.tlog, second.tlog, third.tlog]
    on_disk = json.loads((third.folder / CHAIN_NAME).read_text())["tlogs"]
    assert [e["relative"] for e in on_disk] == [f"../{first.folder.name}/{TLOG_NAME}",
                                                f"../{second.folder.name}/{TLOG_NAME}"]


def make_chain(base: Path) -> list[Path]:
    tlogs = []
    for n in range(3):
        folder = base / f"s{n}"
        folder.mkdir(parents=True)
        (folder / TLOG_NAME).write_bytes(b"frames")
        if tlogs:
            write_chain(folder, tlogs)
        tlogs.append(folder / TLOG_NAME)
    return tlogs


def test_chain_survives_moving_the_sessions_folder(tmp_path):
    make_chain(tmp_path / "old")
    moved = tmp_path / "elsewhere" / "sessions"
    shutil.copytree(tmp_path / "old", moved)
    shutil.rmtree(tmp_path / "old")  # the absolute paths in the chain file now point nowhere
    assert resume_chain(moved / "s2" / TLOG_NAME) == [moved / f"s{n}" / TLOG_NAME for n in range(3)]
    other = tmp_path / "mission-planner.tlog"  # a recording that is not a session: stands alone
    other.write_bytes(b"frames")
    assert resume_chain(other) == [other]


def test_missing_earlier_tlog_is_one_error_before_connecting(tmp_path, capsys):
    tlogs = make_chain(tmp_path / "sessions")
    tlogs[0].unlink()
    with pytest.raises(ResumeError, match="would lose its samples"):
        resume_chain(tlogs[2])
    runs = tmp_path / "runs"
    code = main(["calibrate", "tcp:127.0.0.1:9", "--resume", str(tlogs[2]), "--sessions-dir", str(runs)])
    err = capsys.readouterr().err
    assert code == ExitCode.INPUT
    assert err.startswith("error: ") and str(tlogs[0].parent) in err and "try: " in err
    assert "connect" not in err and "Traceback" not in err
    assert not runs.exists()  # no session was started
