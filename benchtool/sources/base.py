"""What every source shares (the reader thread), and the host-driven sources' framing (FX3 over USB, Linux IIO).

Those devices deliver raw ADIS16405 burst words, not bench-bridge frames. A
:class:`FramingSource` therefore *frames* what it receives into the wire protocol
(``docs/protocol.md``) before anything else happens: an INFO frame built from the registers read on
connect (repeated about once a second), then one SAMPLE frame per burst with a synthesized ``seq``
and a ``t_us`` from the best clock the transport offers. The framed bytes are what goes into the
capture's ``raw.bin`` and what the live decoder is fed, so a capture from any source replays with
``protocol.decode_file`` exactly like a serial one, and the live batches are the replayed batches.

The reader thread that every source shares lives here too: :class:`ReaderSource` (the capture
first, the decoder, the coalesced :class:`SourceUpdate` posts (<= 20 Hz), :class:`LinkStats`, the
statuses), subclassed by :class:`~benchtool.sources.serial_source.SerialSource` (bytes from a
bridge) and :class:`FramingSource` (burst words framed here); each implements only opening, one
poll of its device and closing.

Identification (PROD_ID, the gyro range code) follows the one policy of every source,
:func:`benchtool.sensors.identify` (the policy of the model the PROD_ID names): a host-driven source reads the registers itself before
streaming, so it refuses what that policy refuses (``force=True`` downgrades the forcible refusals to
warnings), where a bridge that only streams records the same findings as warnings.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from .. import BenchtoolError
from .. import protocol
from ..batch import SampleBatch
from .. import sensors
from ..sensors.model import DeviceInfo

__all__ = ["CaptureFailed", "DeviceGone", "FramingSource", "LinkStats", "ReaderSource", "SeqCounter", "SourceUpdate",
           "TimestampGaps", "WireFramer"]

STATUS_WAITING = "waiting"  # port open, no bytes yet
STATUS_STREAMING = "streaming"
STATUS_STALLED = "stalled"
STATUS_DISCONNECTED = "disconnected"
STATUS_STOPPED = "stopped"
STATUS_ERROR = "error"  # the capture could not be written


@dataclass
class _Link:
    port: str
    status: str


@dataclass
class LinkStats(protocol.FrameCounts, _Link):
    """A snapshot of the link (cumulative since start): port and status, the decoder's counts
    (:class:`protocol.FrameCounts`: frames, info_frames, crc_errors, dropped, stale, alarm, saturated)
    and the link's own figures."""

    bytes: int = 0
    rate_hz: float | None = None  # recent sample rate from t_us (dropped samples counted), ~1 s window
    elapsed_s: float = 0.0  # since the port was opened
    idle_s: float = 0.0  # since the last byte (or since opening, before the first)
    message: str | None = None

    def line(self) -> str:
        """One-line status, units in every figure."""
        rate = f"{self.rate_hz:8.1f} Hz" if self.rate_hz is not None else "     -- Hz"
        s = (f"{self.elapsed_s:7.1f} s  {self.frames:9d} frames  {rate}  {self.crc_errors} crc errors  "
             f"{self.dropped} dropped  {self.bytes} B  {self.status}")
        if self.status == STATUS_STALLED:
            s += f" (no bytes for {self.idle_s:.1f} s)"
        return s


@dataclass
class SourceUpdate:
    """What the reader thread posts, at most once per post interval."""

    batch: SampleBatch  # samples decoded since the previous update (may be empty)
    infos: list  # [(sample index, DeviceInfo)] new since the previous update
    gaps: list  # [protocol.Gap] new since the previous update
    status: str
    stats: LinkStats
    message: str | None = None
    final: bool = False  # the last update: the thread has ended


# --- the reader thread every source shares ----------------------------------------------------

class CaptureFailed(Exception):
    """The capture could not be written (``error``: the OSError/ValueError); recording stops."""

    def __init__(self, error: BaseException) -> None:
        super().__init__(str(error))
        self.error = error


class DeviceGone(Exception):
    """The device stopped being usable; ``status`` is the final status, the text the message."""

    def __init__(self, message: str, status: str = STATUS_DISCONNECTED) -> None:
        super().__init__(message)
        self.status = status


def _capture_message(e: BaseException) -> str:
    return str(e) if "recording stopped" in str(e) else f"cannot write the capture: {e}; recording stopped"


class ReaderSource:
    """One reader thread per device: bytes -> capture (first, exactly as received) -> decoder ->
    one coalesced :class:`SourceUpdate` per ``post_interval_s``; link health (streaming, stalled,
    resumed, disconnected, error) and :class:`LinkStats`.

    A source implements :meth:`open` (BenchtoolError if it cannot), :meth:`_is_open`,
    :meth:`_poll` (wait at most ``read_timeout_s``, hand what arrived to :meth:`_record`, return the
    number of device bytes received; raise :class:`DeviceGone` when the device is lost) and
    :meth:`_close`; optionally :meth:`_begin` (first thing in the thread) and :meth:`_finish`
    (stop streaming and record what the device still held; once at the end, also after a fault).
    ``start()`` opens it if need be and starts the thread; ``stop()`` ends it. Updates go to
    ``on_batch(update)`` (called in the reader thread: keep it short) or, without a callback, to the
    ``updates`` queue.
    """

    kind = "device"

    def __init__(self, port: str, capture_writer=None, on_batch=None, stop_event: threading.Event | None = None,
                 *, read_timeout_s: float = 0.05, post_interval_s: float = 0.05, stall_s: float = 1.5,
                 info: DeviceInfo | None = None) -> None:
        if post_interval_s < 1 / 30:
            raise ValueError("post_interval_s must be at least 1/30 s (at most 30 updates a second)")
        self.port = str(port)
        self.capture = capture_writer
        self.on_batch = on_batch
        self.stop_event = stop_event if stop_event is not None else threading.Event()
        self.read_timeout_s = read_timeout_s
        self.post_interval_s = post_interval_s
        self.stall_s = stall_s
        self.updates: queue.Queue = queue.Queue()
        self.decoder = protocol.Decoder(info)
        self.status = STATUS_WAITING
        self.message: str | None = None
        self.error: BaseException | None = None  # what ended the thread, if not a stop
        self.callback_errors = 0
        self.decode_error: str | None = None
        self.posts = 0
        self.bytes_read = 0
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._t_open = 0.0
        self._last_byte: float | None = None
        self._pending = bytearray()
        self._new_batches: list = []
        self._new_infos: list = []
        self._new_gaps: list = []
        self._rate_window: collections.deque = collections.deque()
        self._rate_hz: float | None = None
        self._info_seen: DeviceInfo | None = None
        self._last_t_us = 0
        self._last_post = 0.0

    # --- to implement ----------------------------------------------------------------------
    def open(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _is_open(self) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def _poll(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _begin(self) -> None:
        pass

    def _finish(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _stall_message(self, idle: float) -> str:
        return f"no bytes from {self.port} for {idle:.1f} s"

    # --- lifecycle -------------------------------------------------------------------------
    def start(self) -> "ReaderSource":
        if not self._is_open():
            self.open()
        self._thread = threading.Thread(target=self._run, name=f"{self.kind}:{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the thread to stop and wait for it (it posts a final update, then closes the port)."""
        self.stop_event.set()
        self.join(timeout)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the thread to end; True if it has."""
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> "SerialSource":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- the thread ------------------------------------------------------------------------
    def _record(self, data: bytes) -> None:
        """What arrived: into the capture first (raw bytes are never lost to a decode problem), then
        to the decoder. CaptureFailed if the capture cannot be written."""
        if not data:
            return
        cw = self.capture
        if cw is not None:
            try:
                cw.write(data)
            except (OSError, ValueError) as e:
                raise CaptureFailed(e) from e
        self._pending += data

    def _run(self) -> None:
        cw = self.capture
        if cw is not None and cw.samples is None:
            cw.samples = self.decoder.stats.frames
        self._last_post = time.monotonic()
        final_status = STATUS_STOPPED
        capture_ok = True
        try:
            self._begin()
            while not self.stop_event.is_set():
                try:
                    got = self._poll()
                except DeviceGone as e:
                    final_status = e.status
                    self.message = str(e)
                    self.error = e
                    break
                if got:
                    self.bytes_read += got
                self._tick(time.monotonic(), bool(got))
        except CaptureFailed as e:
            capture_ok = False
            final_status = STATUS_ERROR
            self.error = e.error
            self.message = _capture_message(e.error)
        except BaseException as e:  # a bug: keep what we have, report it
            final_status = STATUS_ERROR
            self.error = e
            self.message = f"{self.kind} reader failed: {type(e).__name__}: {e}"
        finally:
            if capture_ok:
                try:
                    self._finish()  # stop streaming; record what the device still held
                except CaptureFailed as e:
                    final_status = STATUS_ERROR
                    self.error = e.error
                    self.message = _capture_message(e.error)
                except Exception:
                    pass  # the device is gone or failing: what was received is recorded
            self._wind_up(final_status)

    def _wind_up(self, final_status: str) -> None:
        """End of the reader thread, however it ended: decode what is held, sync the capture (with a
        warning event if the device went away or failed), close the device, post the final update."""
        self._decode_pending(final=True)
        cw = self.capture
        if cw is not None:
            try:
                cw.sync()
                if final_status in (STATUS_DISCONNECTED, STATUS_ERROR):
                    cw.event("warning", message=self.message, status=final_status, port=self.port)
            except (OSError, ValueError):
                pass
        try:
            self._close()
        except Exception:
            pass
        self._set_status(final_status)
        self._post(time.monotonic(), final=True)

    def _stall_message(self, idle: float) -> str:
        return f"no bytes from {self.port} for {idle:.1f} s"

    def _tick(self, now: float, got: bool) -> None:
        """Link bookkeeping after each read: streaming / resumed / stalled, the capture's periodic
        sync while idle, and the coalesced post when it is due. Shared by every reader loop."""
        if got:
            if self._last_byte is not None and now - self._last_byte > self.stall_s:
                self._note(f"data from {self.port} resumed after {now - self._last_byte:.1f} s of silence")
            self._last_byte = now
            self._set_status(STATUS_STREAMING)
        else:
            if self.capture is not None:
                try:
                    self.capture.maybe_sync()
                except (OSError, ValueError):
                    pass
            idle = now - (self._last_byte if self._last_byte is not None else self._t_open)
            if idle > self.stall_s and self.status != STATUS_STALLED:
                self._set_status(STATUS_STALLED)
                self._note(self._stall_message(idle))
        if now - self._last_post >= self.post_interval_s:
            self._decode_pending()
            self._post(time.monotonic())

    def _note(self, message: str) -> None:
        self.message = message
        if self.capture is not None:
            try:
                self.capture.event("warning", message=message, port=self.port)
            except (OSError, ValueError):
                pass

    def _set_status(self, status: str) -> None:
        with self._lock:
            self.status = status

    # --- decoding and posting ----------------------------------------------------------------
    def _decode_pending(self, final: bool = False) -> None:
        if self.decode_error is not None:
            self._pending.clear()
            return
        data = bytes(self._pending)
        self._pending.clear()
        if not data and not final:
            return
        try:
            dec = self.decoder.feed(data, final=final)
        except Exception as e:  # the raw bytes are in the capture already; stop decoding only
            self.decode_error = f"{type(e).__name__}: {e}"
            self._note(f"decoder failed ({self.decode_error}); raw bytes are still recorded")
            return
        if len(dec.batch):
            self._new_batches.append(dec.batch)
            self._last_t_us = int(dec.batch.t_us[-1])
        self._new_gaps.extend(dec.gaps)
        for idx, info in dec.infos:
            self._new_infos.append((idx, info))
            self._on_info(idx, info)
        if self.capture is not None:
            self.capture.samples = self.decoder.stats.frames

    def _on_info(self, idx: int, info: DeviceInfo) -> None:
        prev = self._info_seen
        self._info_seen = info
        cw = self.capture
        if cw is None or prev == info:
            return
        try:
            if prev is None:
                fields = {"device": info.to_dict()}
                if not cw.meta.get("serial") and info.serial:
                    fields["serial"] = info.serial
                cw.update_meta(**fields)
                for warn in sensors.identify(info.prod_id, info.sens_avg, can_refuse=False):  # a bridge only streams
                    cw.event("warning", message=warn, sample=idx)
                given = cw.meta.get("serial")
                if given and info.serial and given != info.serial:
                    cw.event("warning", sample=idx,
                             message=f"the bridge reports serial {info.serial}, not {given} as given")
            else:
                cw.event("warning", sample=idx, message=(
                    f"device settings changed: SENS_AVG 0x{info.sens_avg:04X}, SMPL_PRD 0x{info.smpl_prd:04X}, "
                    f"serial {info.serial}"), device=info.to_dict())
        except (OSError, ValueError):
            pass

    def _update_rate(self, now: float) -> None:
        st = self.decoder.stats
        if st.frames == 0:
            return
        t_last = self._last_t_us  # unwrapped µs of the newest sample
        count = st.frames + st.dropped
        w = self._rate_window
        if not w or w[-1][1] != count:
            w.append((now, count, t_last))
        while len(w) > 2 and now - w[1][0] >= 1.0:
            w.popleft()
        if len(w) >= 2 and w[-1][2] > w[0][2]:
            self._rate_hz = (w[-1][1] - w[0][1]) / ((w[-1][2] - w[0][2]) * 1e-6)

    def stats(self) -> LinkStats:
        """Snapshot of the link statistics."""
        now = time.monotonic()
        st = self.decoder.stats
        with self._lock:
            status = self.status
        return LinkStats(
            port=self.port, status=status, bytes=self.bytes_read, **st.frame_counts(), rate_hz=self._rate_hz,
            elapsed_s=now - self._t_open,
            idle_s=now - (self._last_byte if self._last_byte is not None else self._t_open),
            message=self.message)

    def _post(self, now: float, final: bool = False) -> None:
        self._update_rate(now)
        batches, self._new_batches = self._new_batches, []
        infos, self._new_infos = self._new_infos, []
        gaps, self._new_gaps = self._new_gaps, []
        if not batches:
            info = self.decoder.scale_info
            batch = SampleBatch.empty(info.gyro_dps_per_lsb, float(info.gyro_range_dps))
        elif len(batches) == 1:
            batch = batches[0]
        else:
            batch = SampleBatch.concat(batches)
        st = self.stats()
        upd = SourceUpdate(batch, infos, gaps, st.status, st, self.message, final)
        self.posts += 1
        self._last_post = time.monotonic()  # posts start >= post_interval_s apart (but the final one)
        if self.on_batch is not None:
            try:
                self.on_batch(upd)
            except Exception:
                self.callback_errors += 1
        else:
            self.updates.put(upd)





# --- framing ---------------------------------------------------------------------------------

class WireFramer:
    """Turns burst words into wire-protocol bytes: INFO first (:meth:`header`), then SAMPLE frames
    with an INFO frame before every sample whose running index is a multiple of ``info_period``
    (as a bridge does, about once a second)."""

    def __init__(self, info: DeviceInfo, info_period: int) -> None:
        self.info = info
        self.info_frame = protocol.encode_info(info)
        self.info_period = max(1, int(info_period))
        self.samples = 0  # sample frames produced so far

    def header(self) -> bytes:
        return self.info_frame

    def frames(self, seq: np.ndarray, t_us: np.ndarray, words: np.ndarray) -> bytes:
        n = len(seq)
        if n == 0:
            return b""
        body = protocol.encode_samples(seq, t_us, words)
        k0, p, fb = self.samples, self.info_period, protocol.SAMPLE_FRAME_BYTES
        first = max(p, -(-k0 // p) * p)  # the header covers sample 0
        cuts = range(first - k0, n, p)
        self.samples += n
        if not cuts:
            return body
        pieces, prev = [], 0
        for c in cuts:
            pieces += [body[prev * fb: c * fb], self.info_frame]
            prev = c
        pieces.append(body[prev * fb:])
        return b"".join(pieces)


class SeqCounter:
    """Synthesized u16 sequence numbers: consecutive, skipping ``gaps[i]`` numbers before sample i
    where the transport revealed lost samples (so the decoder reports them as dropped)."""

    def __init__(self, start: int = 0) -> None:
        self.next = int(start)

    def take(self, n: int, gaps: np.ndarray | None = None) -> np.ndarray:
        inc = np.ones(n, dtype=np.int64)
        if gaps is not None and n:
            inc += np.asarray(gaps, dtype=np.int64)
        s = self.next - 1 + np.cumsum(inc)
        if n:
            self.next = int(s[-1]) + 1
        return (s & 0xFFFF).astype(np.uint16)


class TimestampGaps:
    """Lost samples from per-sample timestamps (IIO): an interval longer than 1.5 sample periods
    means ``round(dt / period) - 1`` samples are missing before that sample. The period is the
    running median of the normal intervals (started from ``period_guess_ns``), so it follows the
    sensor's real clock. Intervals of zero or less (a clock that went backwards) are reported by
    ``backwards`` and never counted as gaps."""

    def __init__(self, period_guess_ns: float, window: int = 2048) -> None:
        self.period_ns = float(period_guess_ns)
        self.prev_ns: int | None = None
        self._recent = np.zeros(0, dtype=np.int64)
        self.window = int(window)
        self.backwards = 0

    def gaps(self, ts_ns: np.ndarray) -> np.ndarray:
        ts = np.asarray(ts_ns, dtype=np.int64)
        n = ts.shape[0]
        out = np.zeros(n, dtype=np.int64)
        if n == 0:
            return out
        prev = ts[0] if self.prev_ns is None else self.prev_ns
        dt = np.diff(ts, prepend=prev)
        if self.prev_ns is None:
            dt[0] = 0
        p = self.period_ns
        normal = dt[(dt > 0.5 * p) & (dt < 1.5 * p)]
        if normal.size:
            self._recent = np.concatenate((self._recent, normal))[-self.window:]
            p = self.period_ns = float(np.median(self._recent))
        big = dt > 1.5 * p
        out[big] = np.maximum(np.rint(dt[big] / p).astype(np.int64) - 1, 1)
        self.backwards += int(np.count_nonzero(dt[1 if self.prev_ns is None else 0:] <= 0))
        self.prev_ns = int(ts[-1])
        return out


# --- the source ------------------------------------------------------------------------------

class FramingSource(ReaderSource):
    """A source whose device delivers raw burst words that this process frames itself.

    Subclasses implement :meth:`_connect` (open, identify, configure, start streaming; set
    ``self.device_info`` and return), :meth:`_poll` (wait at most ``read_timeout_s`` for data,
    hand any samples to :meth:`_emit_samples`, return the number of device bytes received;
    raise :class:`DeviceGone` when the device is lost), :meth:`_finish` (stop streaming and emit
    what is still buffered; called once at the end, also after a fault) and :meth:`_close`.
    """

    kind = "device"

    def __init__(self, spec: str, *, capture_writer=None, on_batch=None, stop_event=None,
                 read_timeout_s: float = 0.1, post_interval_s: float = 0.05, stall_s: float = 1.5,
                 info_period: int | None = None, force: bool = False, unit_serial: str | None = None) -> None:
        super().__init__(spec, capture_writer=capture_writer, on_batch=on_batch, stop_event=stop_event,
                         read_timeout_s=read_timeout_s, post_interval_s=post_interval_s, stall_s=stall_s)
        self.spec = str(spec)
        self.force = bool(force)
        self.unit_serial = unit_serial or ""
        self.info_period = info_period
        self.device_info: DeviceInfo | None = None
        self.framer: WireFramer | None = None
        self.seq = SeqCounter()
        self.samples_emitted = 0
        self.warnings: list[str] = []
        self._opened = False
        self._header_written = False

    # --- to implement ----------------------------------------------------------------------
    def _connect(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _stall_message(self, idle_s: float) -> str:
        return f"no data from {self.port} for {idle_s:.1f} s"

    # --- lifecycle -------------------------------------------------------------------------
    def open(self) -> None:
        """Connect, identify and start the device streaming (BenchtoolError with a clear message
        if it cannot, or if it is not an ADIS16405 as expected)."""
        if self._opened:
            return
        try:
            self._connect()
        except BaseException:
            try:
                self._close()
            except Exception:
                pass
            raise
        info = self.device_info
        if info is None:  # pragma: no cover - a subclass bug
            raise BenchtoolError(f"{self.port}: connected without reading the device registers")
        period = self.info_period or max(1, int(round(info.nominal_rate_hz)))
        self.framer = WireFramer(info, period)
        self._t_open = time.monotonic()
        self._opened = True

    def _is_open(self) -> bool:
        return self._opened

    # --- emitting --------------------------------------------------------------------------
    def _write_header(self) -> None:
        if not self._header_written:
            self._record(self.framer.header())  # the capture first: what is framed is what is recorded
            self._header_written = True

    def _emit_samples(self, words: np.ndarray, t_us: np.ndarray, gaps: np.ndarray | None = None) -> None:
        """Frame ``words`` ((n, 12) uint16 as read from the sensor) with ``t_us`` (int, µs) and
        synthesized sequence numbers (``gaps[i]`` samples lost before sample i)."""
        n = int(words.shape[0])
        if n == 0:
            return
        self._write_header()
        seq = self.seq.take(n, gaps)
        self._record(self.framer.frames(seq, np.asarray(t_us, dtype=np.int64), words))
        self.samples_emitted += n

    def _warn(self, message: str) -> None:
        self.warnings.append(message)
        self._note(message)

    def _begin(self) -> None:
        for w in self.warnings:  # identification warnings go into the capture too
            self._note(w)
        self._write_header()
