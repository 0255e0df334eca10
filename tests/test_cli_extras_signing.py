"""``--signing-key`` on ``calibrate``, ``restore`` and ``replay --upload``: MAVLink 2 signing from the
command line.

Two signed peers, both plain pymavlink:

* :class:`SigningBridge` puts MAVLink 2 signing in front of the simulated vehicle (which does not
  sign): frames from the tool must carry a valid signature for the key or they are dropped, like
  an ArduPilot with signing on; the vehicle's frames are signed with the key on the way back. A
  whole ``calibrate`` through it only succeeds if every frame the tool sends is signed.
* ``link_peers.SignedAutopilot`` (the link tests' peer) answers PARAM_REQUEST_READ only when it
  is signed, enough for ``restore``.

A bad key file is one sentence and exit code 4, found before anything is connected or read.
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
import threading
import time
from pathlib import Path

import pytest
from link_peers import SignedAutopilot
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.cli import main
from gcs_magcal.logs.param_file import read_param_file
from gcs_magcal.sim import SimVehicle

KEY = bytes(range(100, 132))


class _Out:
    def __init__(self, sock: socket.socket) -> None:
        self.write = sock.sendall


class SigningBridge:
    """TCP on 127.0.0.1 for the tool ⇄ the simulated vehicle's TCP port, signing with ``key``."""

    def __init__(self, vehicle_port: int, key: bytes) -> None:
        self.key = key
        self.vehicle_port = vehicle_port
        self.signed_in = 0  # frames from the tool with a valid signature (forwarded)
        self.dropped = 0  # frames from the tool without one (dropped)
        self._server = socket.socket()
        self._server.bind(("127.0.0.1", 0))
        self._server.listen(1)
        self._server.settimeout(0.2)
        self.port = self._server.getsockname()[1]
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def _pump(self, src: socket.socket, parser: mavlink2.MAVLink, packer: mavlink2.MAVLink, dst: socket.socket,
              count: bool) -> None:
        src.settimeout(0.1)
        while not self._stop.is_set():
            try:
                data = src.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    self.dropped += count
                    continue
                if count:
                    if not msg.get_signed():
                        self.dropped += 1
                        continue
                    self.signed_in += 1
                packer.srcSystem, packer.srcComponent = msg.get_srcSystem(), msg.get_srcComponent()
                with contextlib.suppress(OSError):
                    packer.send(msg)

    def _run(self) -> None:
        tool = None
        while tool is None and not self._stop.is_set():
            with contextlib.suppress(TimeoutError):
                tool, _ = self._server.accept()
        if tool is None:
            return
        vehicle = socket.create_connection(("127.0.0.1", self.vehicle_port), timeout=5)
        checker = mavlink2.MAVLink(None)  # tool → vehicle: only validly signed frames pass
        checker.robust_parsing = True
        checker.signing.secret_key = self.key
        checker.signing.allow_unsigned_callback = None
        plain_out = mavlink2.MAVLink(_Out(vehicle))  # … and go on unsigned
        plain_in = mavlink2.MAVLink(None)  # vehicle → tool, signed on the way
        plain_in.robust_parsing = True
        signer = mavlink2.MAVLink(_Out(tool))
        signer.signing.secret_key = self.key
        signer.signing.sign_outgoing = True
        signer.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        back = threading.Thread(target=self._pump, args=(vehicle, plain_in, signer, tool, False), daemon=True)
        back.start()
        self._threads.append(back)
        try:
            self._pump(tool, checker, plain_out, vehicle, True)
        finally:
            back.join(2.0)
            tool.close()
            vehicle.close()

    def __enter__(self) -> SigningBridge:
        thread = threading.Thread(target=self._run, daemon=True)
        thread.start()
        self._threads.append(thread)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(3.0)
        self._server.close()


def test_calibrate_through_a_signing_vehicle(tmp_path, capsys):
    key_file = tmp_path / "vehicle.key"
    key_file.write_text(KEY.hex() + "\n")  # the 64-hex-digit form
    exported = tmp_path / "export" / "cal.param"
    with SimVehicle("ardupilot", seed=11, motion="tumble", speed=8.0) as sim, \
            SigningBridge(sim.listen_tcp(), KEY) as bridge:
        before = sim.params
        code = main(["calibrate", f"tcp:127.0.0.1:{bridge.port}", "--signing-key", str(key_file), "--yes",
                     "--export-param", str(exported)])
        out = capsys.readouterr().out
        after = sim.params
    assert code == 0, out[-3000:]
    assert bridge.dropped == 0 and bridge.signed_in > 50  # every frame the tool sent was signed
    folder = Path(re.search(r"session saved in\s+(\S+)", out).group(1))
    report = json.loads((folder / "report.json").read_text())
    assert report["uploaded"] and report["verified"]
    written = {k: v for c in report["compasses"] for k, v in c["params"].items()}
    assert written and any(after[k] != before[k] for k in written)
    for name, value in written.items():
        assert after[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
    # the export is the plan that was uploaded
    assert report["exported"] == {"param": str(exported)}
    assert f"exported the calibration as a Mission Planner / MAVProxy .param file: {exported}" in " ".join(
        out.split())  # the line is wrapped at 80 columns
    from_file = read_param_file(exported)
    assert set(from_file) == set(written)
    for name, value in written.items():
        assert from_file[name] == pytest.approx(value, rel=1e-6), name


def test_restore_to_a_signing_vehicle(tmp_path, capsys):
    key_file = tmp_path / "vehicle.key"
    key_file.write_bytes(KEY)  # the 32-raw-byte form
    backup = tmp_path / "backup.param"
    backup.write_text("COMPASS_OFS_X,12.5\n")
    with SignedAutopilot(KEY, {"COMPASS_OFS_X": 12.5}) as peer:
        code = main(["restore", f"tcp:127.0.0.1:{peer.port}", str(backup), "--signing-key", str(key_file), "--json"])
        captured = capsys.readouterr()
        reads = peer.param_reads
    assert code == 0, captured.err
    assert json.loads(captured.out) == {"restored": True, "written": 0}
    assert reads >= 1  # the peer answers only signed requests


@pytest.mark.parametrize("argv", [
    ["calibrate", "tcp:127.0.0.1:9"],
    ["restore", "tcp:127.0.0.1:9", "BACKUP"],
    ["replay", "RECORDING", "--upload", "tcp:127.0.0.1:9"],
])
def test_bad_signing_key_file_is_one_sentence_before_anything_happens(argv, tmp_path, capsys):
    short = tmp_path / "short.key"
    short.write_bytes(b"not a key")
    argv = [str(tmp_path / "none.tlog") if a == "RECORDING" else str(tmp_path / "none.param") if a == "BACKUP"
            else a for a in argv]
    code = main([*argv, "--signing-key", str(short)])
    err = capsys.readouterr().err
    assert code == 4
    message, _, hint = err.partition("\n  try: ")  # the message may wrap at 80 columns
    message = " ".join(message.split())
    assert message.startswith("error: ") and "not a 32-byte MAVLink 2 key" in message, err
    assert str(short) in message  # names the file, not the recording/backup that does not exist either
    assert hint and "try:" not in hint
    assert "Traceback" not in err
    missing = tmp_path / "missing.key"
    code = main([*argv, "--signing-key", str(missing)])
    err = capsys.readouterr().err
    assert code == 4 and err.startswith("error: ") and str(missing) in err and "Traceback" not in err


def test_signing_key_refused_with_the_mavsdk_backend(tmp_path, capsys):
    key_file = tmp_path / "vehicle.key"
    key_file.write_bytes(KEY)
    code = main(["calibrate", "tcp:127.0.0.1:9", "--backend", "mavsdk", "--signing-key", str(key_file)])
    err = capsys.readouterr().err
    assert code == 4 and "pymavlink backend" in err


def test_replay_upload_through_a_signing_vehicle_exports_what_it_wrote(tmp_path, capsys):
    recording = Path(__file__).resolve().parents[1] / "recordings" / "ardupilot_3compass_tumble.tlog"
    key_file = tmp_path / "vehicle.key"
    key_file.write_bytes(KEY)
    exported = tmp_path / "uploaded.params"
    # seed 0 is the vehicle the recording was made on (same device ids)
    with SimVehicle("ardupilot", seed=0, motion="still", speed=8.0) as sim, \
            SigningBridge(sim.listen_tcp(), KEY) as bridge:
        code = main(["replay", str(recording), "--upload", f"tcp:127.0.0.1:{bridge.port}", "--signing-key",
                     str(key_file), "--yes", "--json", "--export-qgc", str(exported)])
        captured = capsys.readouterr()
        after = sim.params
    assert code == 0, captured.err[-3000:]
    assert bridge.dropped == 0 and bridge.signed_in > 20
    report = json.loads(captured.out)
    assert report["uploaded"] and report["verified"] and report["exported"] == {"qgc": str(exported)}
    from_file = read_param_file(exported)
    written = {k: v for c in report["compasses"] for k, v in c["params"].items()}
    assert set(from_file) == set(written) and len(written) == 30
    for name, value in from_file.items():  # the file holds what the vehicle now holds
        assert after[name] == pytest.approx(value, rel=1e-6, abs=1e-9), name
