"""The serial source over a real pseudo-terminal (os.openpty), opened through pyserial."""

import json
import os
import threading
import time
import tty
from types import SimpleNamespace

import numpy as np
import pytest

from benchtool import BenchtoolError, protocol
from benchtool.capture import CaptureWriter, open_capture
from benchtool.cli import main
from benchtool.sensors import adis16405 as adis
from benchtool.sources import serial_source as ss
from benchtool.sources.serial_source import SerialSource
from sourcetools import Collector, wait_for

INFO = adis.DeviceInfo(adis.PROD_ID, 1, 0x0402, 6, "bridge-1.0", "UNIT-7")
FRAME = protocol.SAMPLE_FRAME_BYTES


class Pty:
    def __init__(self):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.name = os.ttyname(slave)
        os.close(slave)  # pyserial opens the slave by name
        self.sent = bytearray()
        self.closed = False

    def write(self, data: bytes) -> None:
        os.write(self.master, data)
        self.sent += data

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            os.close(self.master)


@pytest.fixture
def pty_dev():
    p = Pty()
    yield p
    p.close()


def sample_frames(n: int, start: int = 0) -> tuple[bytes, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(start)
    seq = np.arange(start, start + n)
    words = adis.encode_burst(rng.integers(-200, 200, (n, 3)), rng.integers(-300, 300, (n, 3)),
                              rng.integers(-800, 800, (n, 3)), rng.integers(60, 70, n), np.full(n, 2068))
    t_us = 5000 + seq * 1221
    return protocol.encode_samples(seq, t_us, words), seq, words


def stream(p: Pty, blob: bytes, chunk_sizes=(1, 7, 36, 100, 500, 1476), pause_s=0.01) -> threading.Thread:
    def run():
        i, k = 0, 0
        while i < len(blob):
            n = chunk_sizes[k % len(chunk_sizes)]
            p.write(blob[i:i + n])
            i += n
            k += 1
            time.sleep(pause_s)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_records_exact_bytes_and_decodes(pty_dev, tmp_path):
    data, seq, words = sample_frames(1500)
    bad = bytearray(data[100 * FRAME:101 * FRAME])
    bad[20] ^= 0xFF  # one corrupted frame
    garbage = bytes(range(200, 256)) + b"\xa5\x5a\x01"  # includes a false sync
    blob = (protocol.encode_info(INFO) + data[:100 * FRAME] + bytes(bad) + data[101 * FRAME:700 * FRAME]
            + garbage + data[700 * FRAME:])
    cw = CaptureWriter(tmp_path / "cap", {"procedure": "test"})
    col = Collector()
    src = SerialSource(pty_dev.name, 921600, capture_writer=cw, on_batch=col)
    src.start()
    t0 = time.monotonic()
    th = stream(pty_dev, blob, pause_s=0.003)
    th.join(30)
    assert wait_for(lambda: src.bytes_read == len(blob))
    src.stop()
    elapsed = time.monotonic() - t0
    cw.end("pass")
    cw.close()

    cap = open_capture(tmp_path / "cap")
    assert cap.raw_path.read_bytes() == bytes(pty_dev.sent) == blob  # exactly what was sent
    keep = np.r_[0:100, 101:1500]
    dec = cap.decoded
    np.testing.assert_array_equal(dec.batch.seq, seq[keep])
    np.testing.assert_array_equal(dec.batch.words, words[keep])
    assert dec.stats.dropped == 1 and dec.stats.crc_errors >= 1 and dec.info == INFO
    # the live batches are the same samples as the replay
    live = col.batch()
    np.testing.assert_array_equal(live.seq, dec.batch.seq)
    np.testing.assert_array_equal(live.t_us, dec.batch.t_us)
    np.testing.assert_array_equal(live.index, np.arange(len(keep)))
    assert [i for u in col.updates for i in u.infos] == [(0, INFO)]
    assert [g.first_missing_seq for u in col.updates for g in u.gaps] == [100]
    # device info reached the meta once the INFO frame arrived; events carry sample numbers
    assert cap.meta["device"]["serial"] == "UNIT-7" and cap.meta["serial"] == "UNIT-7"
    assert cap.events[-1]["event"] == "end" and cap.events[-1]["sample"] == len(keep)
    # coalesced: at most 30 callbacks a second, never one per sample
    final = col.updates[-1]
    assert final.final and final.status == "stopped"
    assert len(col.updates) <= 30 * elapsed + 2
    intervals = np.diff(col.times[:-1])
    assert intervals.size and intervals.min() >= 1 / 30 - 0.005
    assert final.stats.frames == len(keep) and final.stats.bytes == len(blob)
    assert final.stats.rate_hz is None or final.stats.rate_hz > 0


def test_updates_queue_without_callback(pty_dev):
    data, _, _ = sample_frames(300)
    src = SerialSource(pty_dev.name).start()
    pty_dev.write(data)
    assert wait_for(lambda: src.bytes_read == len(data))
    src.stop()
    ups = []
    while not src.updates.empty():
        ups.append(src.updates.get_nowait())
    assert ups[-1].final and sum(len(u.batch) for u in ups) == 300


def test_disconnect_mid_stream_keeps_capture(pty_dev, tmp_path):
    data, _, _ = sample_frames(2000)
    cw = CaptureWriter(tmp_path / "cap", {})
    col = Collector()
    src = SerialSource(pty_dev.name, capture_writer=cw, on_batch=col).start()
    pty_dev.write(protocol.encode_info(INFO))
    for i in range(0, 800 * FRAME, 40 * FRAME):
        pty_dev.write(data[i:i + 40 * FRAME])
        time.sleep(0.01)
    assert wait_for(lambda: src.bytes_read == len(pty_dev.sent))
    pty_dev.write(data[800 * FRAME:800 * FRAME + 17])  # half a frame in flight
    time.sleep(0.1)
    t_close = time.monotonic()
    pty_dev.close()  # the cable is pulled
    assert wait_for(lambda: not src.running, timeout=2.0)
    t_seen = next(t for t, s in col.timed_statuses() if s == "disconnected")
    assert t_seen - t_close < 2.0
    final = col.updates[-1]
    assert final.final and final.status == "disconnected" and pty_dev.name in final.message
    # capture kept: everything the source read is in raw.bin, and it is a prefix of what was sent
    raw = (tmp_path / "cap" / "raw.bin").read_bytes()
    assert len(raw) == src.bytes_read >= 800 * FRAME and raw == bytes(pty_dev.sent[:len(raw)])
    assert cw.bytes_synced == cw.bytes_written  # synced on disconnect
    cw.end("fail", reason=final.message)
    cw.close()
    cap = open_capture(tmp_path / "cap")
    assert cap.decoded.stats.frames == 800
    assert any(e["event"] == "warning" and "disconnected" in e["message"] for e in cap.events)


def test_stalled_then_resumed(pty_dev, tmp_path):
    data, _, _ = sample_frames(400)
    cw = CaptureWriter(tmp_path / "cap", {})
    col = Collector()
    src = SerialSource(pty_dev.name, capture_writer=cw, on_batch=col).start()
    pty_dev.write(data[:200 * FRAME])
    assert wait_for(lambda: src.bytes_read == 200 * FRAME)
    t_last = time.monotonic()
    assert wait_for(lambda: src.status == "stalled", timeout=2.5)
    assert time.monotonic() - t_last < 2.0
    assert wait_for(lambda: any(s == "stalled" for _, s in col.timed_statuses()), timeout=0.5)
    t_stall = next(t for t, s in col.timed_statuses() if s == "stalled")
    assert 1.4 < t_stall - t_last < 2.0
    pty_dev.write(data[200 * FRAME:])
    assert wait_for(lambda: src.status == "streaming" and src.bytes_read == len(data))
    src.stop()
    cw.close()
    msgs = [e["message"] for e in open_capture(tmp_path / "cap").events if e["event"] == "warning"]
    assert any("no bytes" in m for m in msgs) and any("resumed" in m for m in msgs)


def test_decoder_failure_loses_no_bytes(pty_dev, tmp_path):
    data, _, _ = sample_frames(300)
    cw = CaptureWriter(tmp_path / "cap", {})
    src = SerialSource(pty_dev.name, capture_writer=cw, on_batch=lambda u: None)

    def broken(*a, **k):
        raise RuntimeError("decoder bug")

    src.decoder.feed = broken
    src.start()
    pty_dev.write(data)
    assert wait_for(lambda: src.bytes_read == len(data))
    src.stop()
    cw.close()
    assert (tmp_path / "cap" / "raw.bin").read_bytes() == data
    assert "decoder bug" in src.decode_error


def test_callback_errors_do_not_stop_recording(pty_dev, tmp_path):
    data, _, _ = sample_frames(300)
    cw = CaptureWriter(tmp_path / "cap", {})

    def bad(u):
        raise ValueError("ui bug")

    src = SerialSource(pty_dev.name, capture_writer=cw, on_batch=bad).start()
    stream(pty_dev, data, chunk_sizes=(500,), pause_s=0.02).join(10)
    assert wait_for(lambda: src.bytes_read == len(data))
    src.stop()
    cw.close()
    assert src.callback_errors > 0 and (tmp_path / "cap" / "raw.bin").read_bytes() == data


def test_port_is_opened_exclusively(pty_dev):
    src = SerialSource(pty_dev.name).start()
    try:
        with pytest.raises(BenchtoolError, match=f"{pty_dev.name}: it is in use"):
            SerialSource(pty_dev.name).start()
    finally:
        src.stop()


def test_open_failure_names_the_port(tmp_path):
    with pytest.raises(BenchtoolError, match="/dev/does-not-exist"):
        SerialSource("/dev/does-not-exist").start()
    with pytest.raises(ValueError):
        SerialSource("/dev/x", post_interval_s=0.01)


def test_list_ports(monkeypatch):
    fake = [SimpleNamespace(device="/dev/ttyACM1", description="bridge", vid=0x0483, pid=0x5740,
                            serial_number="B1", manufacturer="ST", hwid="USB VID:PID=0483:5740"),
            SimpleNamespace(device="/dev/ttyS0", description="n/a", vid=None, pid=None,
                            serial_number=None, manufacturer=None, hwid="n/a")]
    monkeypatch.setattr(ss.serial.tools.list_ports, "comports", lambda: fake)
    ports = ss.list_ports()
    assert ports[0] == {"device": "/dev/ttyACM1", "description": "bridge", "vid_pid": "0483:5740",
                        "serial_number": "B1", "manufacturer": "ST", "hwid": "USB VID:PID=0483:5740"}
    assert ports[1]["vid_pid"] is None


# --- the record command ----------------------------------------------------------------------

HANG_S = 60.0  # bounds a real hang only: the feeders below wait on the recorder's state, not the clock


def test_cli_record(pty_dev, tmp_path, capsys):
    data, _, _ = sample_frames(1600)
    blob = protocol.encode_info(INFO) + data
    out = tmp_path / "rec"

    def feed():
        # the bridge starts sending once the recorder has the port open (it opens it before it
        # creates the capture directory); then all of it at once, in pieces (no fixed sleeps: the
        # whole 1600 frames are in well within the duration however busy the machine)
        wait_for(lambda: out.is_dir(), HANG_S)
        for i in range(0, len(blob), 200 * FRAME):
            pty_dev.write(blob[i:i + 200 * FRAME])

    th = threading.Thread(target=feed, daemon=True)
    th.start()
    rc = main(["record", pty_dev.name, str(out), "--duration", "3", "--serial", "UNIT-7"])
    th.join(HANG_S)
    assert rc == 0
    o = capsys.readouterr().out
    assert "frames" in o and " Hz" in o and "outcome pass" in o and "1600 samples" in o
    assert (out / "raw.bin").read_bytes() == blob
    meta = json.loads((out / "meta.json").read_text())
    assert meta["outcome"] == "pass" and meta["device"]["serial"] == "UNIT-7" and meta["port"] == pty_dev.name
    assert meta["serial"] == "UNIT-7" and meta["procedure"] == "record" and "ended" in meta


def test_cli_record_disconnect_is_an_error_with_capture_kept(pty_dev, tmp_path, capsys):
    data, _, _ = sample_frames(400)
    out = tmp_path / "rec"
    closed = []

    def feed():
        wait_for(lambda: out.is_dir(), HANG_S)  # the recorder has the port open
        pty_dev.write(data)
        # unplugged once the recorder has every byte on disk (waited on, not a fixed time)
        wait_for(lambda: (out / "raw.bin").is_file() and (out / "raw.bin").stat().st_size >= len(data), HANG_S)
        closed.append(time.monotonic())
        pty_dev.close()

    threading.Thread(target=feed, daemon=True).start()
    rc = main(["record", pty_dev.name, str(out)])
    assert rc == 2 and closed and time.monotonic() - closed[0] < 3.0  # the end seen at once, not a timeout
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "disconnected" in err and pty_dev.name in err and str(out) in err
    assert (out / "raw.bin").read_bytes() == data
    assert json.loads((out / "meta.json").read_text())["outcome"] == "fail"


def test_cli_record_bad_port_and_existing_dir(tmp_path, capsys, pty_dev):
    out = tmp_path / "rec"
    assert main(["record", "/dev/does-not-exist", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "/dev/does-not-exist" in err
    assert not out.exists()  # nothing created
    out.mkdir()
    (out / "raw.bin").write_bytes(b"precious")
    assert main(["record", pty_dev.name, str(out), "--duration", "0.2"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "raw.bin").read_bytes() == b"precious"
    assert main(["record", pty_dev.name, str(tmp_path / "r2"), "--serial", "../evil"]) == 2
    assert "invalid serial" in capsys.readouterr().err and not (tmp_path / "r2").exists()
