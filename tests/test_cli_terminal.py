"""A pilot at a terminal: ``calibrate`` under a pseudo-terminal, answering the yes/no prompt.

The command runs in a subprocess whose stdin/stdout/stderr are the slave side of a pty (so it
sees a real TTY: the live screen, the prompt); the test reads the master side until the prompt
appears and types the answer, as a person would.
"""

import fcntl
import os
import pty
import select
import struct
import subprocess
import sys
import termios
import time

import pytest

from gcs_magcal.sim import SimVehicle


def run_under_pty(args: list[str], env: dict, answer: bytes, timeout_s: float = 90.0) -> tuple[int, str]:
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    proc = subprocess.Popen([sys.executable, "-m", "gcs_magcal.cli", *args], stdin=slave, stdout=slave,
                            stderr=slave, env=env, close_fds=True)
    os.close(slave)
    output = b""
    answered = False
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # EIO: the child closed the terminal
                    break
                if not chunk:
                    break
                output += chunk
                if not answered and b"[y/N]" in output:
                    os.write(master, answer)
                    answered = True
            elif proc.poll() is not None:
                break
        code = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
    assert answered, output.decode(errors="replace")[-2000:]
    return code, output.decode(errors="replace")


@pytest.mark.parametrize("answer, uploads", [(b"y\n", True), (b"n\n", False)])
def test_prompt_on_a_real_terminal_decides_the_upload(answer, uploads, tmp_path):
    env = dict(os.environ, GCS_MAGCAL_SESSIONS_DIR=str(tmp_path / "sessions"),
               GCS_MAGCAL_BACKUP_DIR=str(tmp_path / "backups"), RERUN_ANALYTICS="false", TERM="xterm")
    with SimVehicle("ardupilot", seed=4, motion="tumble", speed=10.0) as sim:
        before = sim.params
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        code, screen = run_under_pty(["calibrate", url], env, answer)
        after = sim.params
    assert code == 0, screen[-2000:]
    assert "Write these parameters to the vehicle?" in screen
    assert "parameter plan" in screen and "heading error" in screen
    changed = [name for name in before if before[name] != after[name]]
    if uploads:
        assert any(name.startswith("COMPASS_OFS") for name in changed)
        assert "verified" in screen
    else:
        assert changed == []
        assert "the pilot said no" in screen
