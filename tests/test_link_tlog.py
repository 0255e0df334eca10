"""Tlogs: writer → scanner/replay round trip, corrupt and truncated bytes, calibration in force."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.calibration import Calibration
from gcs_magcal.errors import InputError, LinkError
from gcs_magcal.firmware import MagDecoder
from gcs_magcal.link import open_link
from gcs_magcal.link.samples import stream_samples
from gcs_magcal.link.tlog import TlogLink, TlogWriter, reference_events
from gcs_magcal.logs.records import scan_tlog
from gcs_magcal.sim import SimVehicle

T0_US = 1_765_000_000_000_000
RECORDINGS = Path(__file__).resolve().parent.parent / "recordings"


def _frames(n: int = 200, seed: int = 0) -> list[tuple[bytes, dict]]:
    """A seeded mix of wanted and unwanted messages, MAVLink 1 and 2, some signed."""
    rng = np.random.default_rng(seed)
    ap = mavlink2.MAVLink(None, 1, 1)
    signed = mavlink2.MAVLink(None, 1, 1)
    signed.signing.secret_key = bytes(range(32))
    signed.signing.sign_outgoing = True
    out: list[tuple[bytes, dict]] = [(ap.heartbeat_encode(2, 3, 0, 0, 3).pack(ap), {"type": "HEARTBEAT"})]
    for i in range(n):
        mag = rng.integers(-600, 600, 3)
        # id = 0 and temperature = 0 are the last wire fields: MAVLink 2 trims them off.
        raw = ap.raw_imu_encode(1000 * i, 1, 2, 3, 4, 5, 6, *mag.tolist(), 0, 0)
        mav = signed if i % 7 == 3 else ap
        out.append((raw.pack(mav, force_mavlink1=i % 11 == 5), {"type": "RAW_IMU", "xmag": int(mag[0]),
                                                                  "ymag": int(mag[1]), "zmag": int(mag[2])}))
        if i % 5 == 0:
            att = ap.attitude_encode(1000 * i, 0.1 * i, -0.2, 1.5, 0, 0, 0)
            out.append((att.pack(ap), {"type": "ATTITUDE", "roll": np.float32(0.1 * i)}))
            out.append((ap.sys_status_encode(*[0] * 13).pack(ap), {"type": "SYS_STATUS"}))
        if i % 50 == 0:
            pv = ap.param_value_encode(b"COMPASS_OFS_X", float(i), mavlink2.MAV_PARAM_TYPE_REAL32, 300, 7)
            out.append((pv.pack(ap), {"type": "PARAM_VALUE", "value": float(i)}))
    return out


def _write(path: Path, frames) -> list[int]:
    stamps = []
    with TlogWriter(path) as writer:
        for k, (frame, _) in enumerate(frames):
            stamps.append(T0_US + 1000 * k)
            writer.write(frame, stamps[-1])
    return stamps


def test_round_trip_scan_and_replay(tmp_path) -> None:
    frames = _frames()
    stamps = _write(tmp_path / "a.tlog", frames)
    assert any(f[1] < 26 for f, meta in frames if meta["type"] == "RAW_IMU" and f[0] == 0xFD)  # trimmed payloads
    scan = scan_tlog(tmp_path / "a.tlog")
    assert scan.frames == len(frames) and scan.walk.skipped_bytes == scan.walk.truncated_bytes == 0
    raw = scan.messages["RAW_IMU"]
    expect = [m for _, m in frames if m["type"] == "RAW_IMU"]
    assert raw["xmag"].tolist() == [m["xmag"] for m in expect]
    assert raw["zmag"].tolist() == [m["zmag"] for m in expect]
    assert set(raw["temperature"].tolist()) == {0} and set(raw["xacc"].tolist()) == {1}
    raw_stamps = [s for s, (_, m) in zip(stamps, frames, strict=True) if m["type"] == "RAW_IMU"]
    assert raw["t_us"].tolist() == raw_stamps
    assert scan.messages["ATTITUDE"]["roll"].tolist() == [m["roll"] for _, m in frames if m["type"] == "ATTITUDE"]
    assert [p[2:4] for p in scan.param_values()] == [("COMPASS_OFS_X", m["value"]) for _, m in frames
                                                      if m["type"] == "PARAM_VALUE"]
    assert scan.counts[mavlink2.MAVLINK_MSG_ID_SYS_STATUS] == 40  # counted, never decoded
    assert "SYS_STATUS" not in scan.messages

    link = open_link(str(tmp_path / "a.tlog"))
    assert isinstance(link, TlogLink) and link.autopilot == "ardupilot"
    sub = link.subscribe()
    seen = []
    while (msg := sub.get()) is not None:
        seen.append((msg.get_type(), round(msg._timestamp * 1e6)))
    assert seen == [(m["type"], s) for s, (_, m) in zip(stamps, frames, strict=True)]
    assert link.ended and link.params.cache["COMPASS_OFS_X"] == 150.0
    with pytest.raises(LinkError, match="recording"):
        link.params.set("COMPASS_OFS_X", 1.0)


def test_corrupt_and_truncated_bytes_are_skipped_and_counted(tmp_path) -> None:
    frames = _frames(300, seed=1)
    _write(tmp_path / "good.tlog", frames)
    data = bytearray((tmp_path / "good.tlog").read_bytes())
    n_raw = sum(m["type"] == "RAW_IMU" for _, m in frames)
    offsets = [0]
    for frame, _ in frames:
        offsets.append(offsets[-1] + 8 + len(frame))
    bad = data[:]
    bad[offsets[40] + 8 + 12] ^= 0x5A  # a payload byte of record 40: CRC fails
    bad[offsets[120] + 8 + 1] = 0xF0  # the length byte of record 120: the chain breaks
    bad = bad[:offsets[200]] + bytes([0xFD, 0x13, 0x00] * 13) + bad[offsets[200]:]  # junk between records
    bad = bad[:-7]  # the last record cut short
    (tmp_path / "bad.tlog").write_bytes(bytes(bad))
    scan = scan_tlog(tmp_path / "bad.tlog")
    assert scan.walk.skipped_bytes >= 39 and scan.walk.resyncs >= 2 and scan.walk.truncated_bytes > 0
    got = len(scan.messages["RAW_IMU"]["xmag"])
    assert n_raw - 4 <= got < n_raw
    assert sum(scan.bad_crc.values()) >= 1
    replay = TlogLink(tmp_path / "bad.tlog")
    sub = replay.subscribe({"RAW_IMU"})
    count = 0
    while sub.get() is not None:
        count += 1
    assert count == got and replay.stats["bad"] >= 1 and replay.stats["truncated_bytes"] > 0


@pytest.mark.parametrize("size", [0, 5, 20, 4000])
def test_garbage_never_crashes_the_scanner(tmp_path, size: int) -> None:
    junk = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8)
    junk[::97] = 0xFD  # plenty of false frame starts
    (tmp_path / "junk.tlog").write_bytes(junk.tobytes())
    scan = scan_tlog(tmp_path / "junk.tlog")
    assert sum(len(v["t_us"]) for v in scan.messages.values()) == 0
    assert scan.walk.skipped_bytes + scan.walk.truncated_bytes + 0 <= size
    with pytest.raises(InputError, match="no heartbeat"):
        TlogLink(tmp_path / "junk.tlog")


def test_writer_flushes_without_close(tmp_path) -> None:
    writer = TlogWriter(tmp_path / "live.tlog", flush_s=0.2)
    frame = _frames(1)[0][0]
    writer.write(frame)
    deadline = time.monotonic() + 3.0
    while (tmp_path / "live.tlog").stat().st_size == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert (tmp_path / "live.tlog").stat().st_size == 8 + len(frame)
    writer.close()


def test_replay_unapplies_the_calibration_in_force_at_each_sample(tmp_path) -> None:
    """Record a live session whose COMPASS_OFS_X changes mid-stream, replay it offline.

    The vehicle is still, so the raw field is constant: un-applied with the calibration in
    force per sample it stays put across the change, while the streamed value jumps 10 µT.
    Samples before any parameter was heard are flagged, not guessed.
    """
    tlog = tmp_path / "session.tlog"
    with SimVehicle("ardupilot", seed=3, motion="still") as sim:
        port = sim.listen_tcp()
        sim.start()
        with open_link(f"tcp:127.0.0.1:{port}", tlog_path=tlog, heartbeat_timeout_s=5) as link:
            with link.subscribe({"RAW_IMU"}) as sub:
                assert link.set_message_rate(mavlink2.MAVLINK_MSG_ID_RAW_IMU, 25.0)
                for _ in range(5):  # streaming before the parameters are known
                    assert sub.get(2.0) is not None
            ofs_x = link.params.fetch_all()["COMPASS_OFS_X"]
            time.sleep(0.6)
            assert link.params.set("COMPASS_OFS_X", ofs_x + 100.0).ok  # +100 mG = +10 µT on the stream
            time.sleep(0.6)
    replay = open_link(str(tlog))
    decoder = MagDecoder(replay.firmware, replay.params.fetch_all())
    samples = [s for s in stream_samples(replay, decoder) if s.instance == 0]
    assert not samples[0].calibration_known  # before any COMPASS_* was in the log
    known = [s for s in samples if s.calibration_known]
    streamed_x = np.array([s.streamed_ut[0] for s in known])
    raw_x = np.array([s.raw_ut[0] for s in known])
    jump = int(np.argmax(np.abs(np.diff(streamed_x)))) + 1
    before, after = slice(max(0, jump - 10), jump), slice(jump, jump + 10)
    assert streamed_x[after].mean() - streamed_x[before].mean() == pytest.approx(10.0, abs=1.0)
    assert raw_x[after].mean() - raw_x[before].mean() == pytest.approx(0.0, abs=1.0)


def _recorded_tlogs() -> list[Path]:
    return sorted(RECORDINGS.glob("*.tlog"))


@pytest.mark.skipif(not _recorded_tlogs(), reason="no .tlog in recordings/ yet")
@pytest.mark.parametrize("path", _recorded_tlogs(), ids=lambda p: p.name)
def test_recordings_replay(path: Path) -> None:
    """Each committed recording scans to its sidecar's message counts and replays.

    With a truth calibration per compass, the replayed raw samples (un-applied with the
    calibration in force at each sample — some recordings change COMPASS_OFS_X mid-way)
    lie on the true field sphere; a wrong un-apply after the change would miss by µT.
    """
    sidecar = path.with_suffix(".json")
    meta = json.loads(sidecar.read_text()) if sidecar.exists() else {}
    scan = scan_tlog(path)
    for name, expected in meta.get("message_counts", {}).items():
        if name in scan.messages:
            assert expected - 1 <= len(scan.messages[name]["t_us"]) <= expected, name
    link = open_link(str(path))
    if "autopilot" in meta:
        assert link.autopilot == meta["autopilot"]
    if meta.get("truncated_mid_frame"):
        assert scan.walk.truncated_bytes > 0 and link.stats["truncated_bytes"] > 0
    from gcs_magcal import events as ev
    from gcs_magcal.logs.recording import scan as scan_recording

    # the reference reader: the firmware bound to the vehicle's list, as a session's decoder is
    samples = [e.sample for e in reference_events(scan_recording(path))
               if isinstance(e, ev.SampleEvent) and e.sample.calibration_known]
    assert samples
    if meta.get("flight"):
        return  # in flight the motors' field is in the samples, uncompensated: not on the sphere
    for spec in meta.get("compasses", []):
        strength = spec.get("calibration", {}).get("field_strength_ut", meta.get("field_strength_ut"))
        if "calibration" not in spec or strength is None:
            continue
        reoriented = any(r["new_orientation"] != r["old_orientation"] and r["compass_id"] == spec.get("slot")
                         for e in meta.get("events", []) for r in e.get("onboard_reports", []))
        if spec.get("orientation_in_force", spec.get("orientation")) != spec.get("orientation") \
                or "ORIENT" in json.dumps(meta.get("events", [])) or reoriented:
            continue  # a mount rotation wrong or changed in the log: the truth is in another frame
        cal = Calibration(np.array(spec["calibration"]["offset_ut"]), np.array(spec["calibration"]["matrix"]),
                          strength)
        raw = np.array([s.raw_ut for s in samples if s.instance == spec["instance"]])
        assert len(raw), f"no samples of compass {spec['instance']}"
        error = np.abs(np.linalg.norm(cal.correct(raw), axis=1) - cal.field_strength)
        assert np.percentile(error, 90) < 2.0, spec["instance"]  # disturbance recordings: < 10 % outliers


def test_stale_duplicate_and_reboot_times_per_compass(tmp_path) -> None:
    """Per compass: an equal time_boot_ms is a duplicate, an older one stale, a jump back > 2 s a reboot."""
    mav = mavlink2.MAVLink(None, 1, 1)
    frames = [mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav)]
    for t_ms, instance in [(5000, 0), (5020, 0), (5010, 0), (5020, 0), (5000, 1), (5040, 0), (100, 0), (120, 0)]:
        cls = mav.scaled_imu_encode if instance == 0 else mav.scaled_imu2_encode
        frames.append(cls(t_ms, 0, 0, 0, 0, 0, 0, 200, 10, -400, 0).pack(mav))
    with TlogWriter(tmp_path / "t.tlog") as writer:
        for k, frame in enumerate(frames):
            writer.write(frame, T0_US + k)
    link = open_link(str(tmp_path / "t.tlog"))
    stream = stream_samples(link, MagDecoder(link.firmware, {}))
    got = [(s.instance, s.time_us // 1000) for s in stream]
    assert got == [(0, 5000), (0, 5020), (1, 5000), (0, 5040), (0, 100), (0, 120)]
    assert stream.counts.stale == {0: 1} and stream.counts.duplicates == {0: 1} and stream.counts.reboots == 1


def test_realtime_replay_keeps_the_recorded_pace(tmp_path) -> None:
    frames = _frames(30)
    with TlogWriter(tmp_path / "r.tlog") as writer:
        for k, (frame, _) in enumerate(frames):
            writer.write(frame, T0_US + 10_000 * k)  # 10 ms apart
    span_s = 0.01 * (len(frames) - 1)
    link = open_link(str(tmp_path / "r.tlog"), realtime=True)
    sub = link.subscribe()
    start = time.monotonic()
    n = 0
    while sub.get(5.0) is not None:
        n += 1
    assert n == len(frames)
    assert time.monotonic() - start >= span_s * 0.95  # never ahead of the recording
    fast = open_link(str(tmp_path / "r.tlog")).subscribe()
    assert fast.get(0.0) is not None  # as fast as possible: available at once


def test_telemetry_attitude_from_euler_and_quaternion_agree() -> None:
    """ATTITUDE (ZYX Euler) and ATTITUDE_QUATERNION give the same body→NED quaternion."""
    from gcs_magcal.attitude import q_from_euler as euler_to_quaternion
    from gcs_magcal.link.samples import Telemetry

    mav = mavlink2.MAVLink(None, 1, 1)
    roll, pitch, yaw = 0.3, -0.4, 2.5
    q = euler_to_quaternion(roll, pitch, yaw)
    # Hamilton, body→NED: a pure yaw of +90° maps body x (forward) to NED east.
    qz = euler_to_quaternion(0.0, 0.0, np.pi / 2)
    w, v = qz[0], qz[1:]
    east = (w * w - v @ v) * np.array([1.0, 0, 0]) + 2 * (v @ [1.0, 0, 0]) * v + 2 * w * np.cross(v, [1.0, 0, 0])
    assert east == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)
    from_euler = Telemetry().with_message(mav.attitude_encode(5, roll, pitch, yaw, 0, 0, 0))
    from_quat = Telemetry().with_message(mav.attitude_quaternion_encode(5, *q.tolist(), 0, 0, 0))
    assert from_euler.attitude_q == pytest.approx(q)
    assert from_quat.attitude_q == pytest.approx(q, abs=1e-6)
    assert (from_quat.roll_rad, from_quat.pitch_rad, from_quat.yaw_rad) == pytest.approx((roll, pitch, yaw), abs=1e-6)


@pytest.mark.parametrize("window_bytes", [4096, 65536, 1 << 24])
def test_windowed_walk_finds_the_records_of_the_whole_file_walk(window_bytes: int) -> None:
    """walk_windows (bounded memory) gives the records walk_records finds in the whole file,
    on a clean recording and on one with junk inserted and a record cut at the end."""
    from gcs_magcal.logs.records import WalkStats, read_buffer, walk_records, walk_windows

    clean = read_buffer(RECORDINGS / "ardupilot_3compass_tumble.tlog")
    rng = np.random.default_rng(5)
    damaged = np.insert(clean, [20_000, 90_000, 150_000], rng.integers(0, 256, 3).astype(np.uint8))[:-5]
    for buf in (clean, damaged):
        starts, lengths, whole = walk_records(buf)
        stats = WalkStats()
        got = [(w.base + w.starts, w.lengths) for w in walk_windows(buf, stats, window_bytes=window_bytes)]
        assert np.array_equal(np.concatenate([g[0] for g in got]), starts)
        assert np.array_equal(np.concatenate([g[1] for g in got]), lengths)
        assert stats.records == whole.records and stats.truncated_bytes == whole.truncated_bytes
        assert stats.skipped_bytes == whole.skipped_bytes


@pytest.mark.parametrize("name", ["ardusub-small.tlog", "px4_onboard_sides.tlog", "flight_box_B_trim.tlog"])
@pytest.mark.parametrize("window_bytes", [12_345, 65_536])
def test_a_stretch_cut_mid_record_is_walked_as_the_whole_file(name: str, window_bytes: int) -> None:
    """Every stretch but the last ends inside a record. The stretch is still a clean tiling (the
    fast path), and a stray 0xFD/0xFE in the cut record's payload is not taken for a frame: no
    resynchronisation nor skipped bytes that the whole-file walk does not also report."""
    from gcs_magcal.logs.records import WalkStats, read_buffer, walk_records, walk_windows

    buf = read_buffer(RECORDINGS / name)
    starts, _, whole = walk_records(buf)
    stats = WalkStats()
    got = np.concatenate([w.base + w.starts for w in walk_windows(buf, stats, window_bytes=window_bytes)])
    assert np.array_equal(got, starts)
    assert (stats.resyncs, stats.skipped_bytes, stats.records) == (whole.resyncs, whole.skipped_bytes, whole.records)
