"""The pyserial source: one reader thread per bridge, port -> bytes -> capture + decoded batches.

Every chunk read is appended to the capture *first*, exactly as received, so nothing is lost even
if decoding fails. Decoding is batched: the thread feeds a :class:`benchtool.protocol.Decoder` and
posts one coalesced :class:`SourceUpdate` (samples concatenated, new INFO frames, gaps, link
statistics) per ``post_interval_s`` (default 50 ms, i.e. at most 20 updates a second), never one
per sample.

Link health: no bytes for more than ``stall_s`` (1.5 s) -> status ``"stalled"`` (posted within
2 s); the port closing or disappearing -> ``"disconnected"`` with a message naming the port, the
capture synced and kept, and the thread ends. ``"stopped"`` when asked to stop.

On POSIX the thread waits on the port's file descriptor with ``select`` and reads with
``os.read``: pyserial's own ``read(n)`` drops bytes it already read when the device vanishes in
the middle of the call, which would lose the last bytes before an unplug.
"""

from __future__ import annotations

import os
import queue
import select
import sys
import threading
import time

from .. import BenchtoolError
from ..sensors.model import DeviceInfo
from .base import (STATUS_DISCONNECTED, STATUS_ERROR, STATUS_STALLED, STATUS_STOPPED, STATUS_STREAMING,  # noqa: F401
                   STATUS_WAITING, DeviceGone, LinkStats, ReaderSource, SourceUpdate)

try:  # pyserial is a declared dependency; import lazily-failing so list_ports gives a clear error
    import serial
    import serial.tools.list_ports
except ImportError:  # pragma: no cover
    serial = None

def list_ports() -> list[dict]:
    """Serial ports on this machine: [{device, description, vid_pid ("0483:5740" or None),
    serial_number, manufacturer, hwid}]."""
    if serial is None:  # pragma: no cover
        raise BenchtoolError("pyserial is not installed")
    out = []
    for p in sorted(serial.tools.list_ports.comports(), key=lambda p: p.device):
        vid_pid = f"{p.vid:04X}:{p.pid:04X}" if p.vid is not None and p.pid is not None else None
        out.append({"device": p.device, "description": p.description, "vid_pid": vid_pid,
                    "serial_number": p.serial_number, "manufacturer": p.manufacturer, "hwid": p.hwid})
    return out


class _Disconnected(Exception):
    pass


class SerialSource(ReaderSource):
    """Read a bench bridge on ``port`` in a thread (the thread, the posts and the link statistics
    are :class:`~benchtool.sources.base.ReaderSource`'s). ``start()`` opens the port
    (BenchtoolError if it cannot) and starts the thread; ``stop()`` ends it. Updates go to
    ``on_batch(update)`` (called in the reader thread: keep it short) or, without a callback, to the
    ``updates`` queue.
    """

    kind = "serial"

    def __init__(self, port: str, baud: int = 921600, capture_writer=None, on_batch=None,
                 stop_event: threading.Event | None = None, *, read_timeout_s: float = 0.05,
                 post_interval_s: float = 0.05, stall_s: float = 1.5, coalesce_s: float = 0.005,
                 info: DeviceInfo | None = None) -> None:
        super().__init__(port, capture_writer, on_batch, stop_event, read_timeout_s=read_timeout_s,
                         post_interval_s=post_interval_s, stall_s=stall_s, info=info)
        self.baud = int(baud)
        self.coalesce_s = coalesce_s
        self._ser = None

    # --- lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:
        """Open the port (BenchtoolError with the port name if it cannot be opened)."""
        if serial is None:  # pragma: no cover
            raise BenchtoolError("pyserial is not installed")
        try:
            # exclusive (POSIX flock): a second reader on the same port would steal bytes
            extra = {"exclusive": True} if os.name == "posix" else {}
            self._ser = serial.Serial(self.port, self.baud, timeout=self.read_timeout_s, **extra)
        except (serial.SerialException, OSError, ValueError) as e:
            en = getattr(e, "errno", None)
            if "exclusively lock" in str(e):
                reason = "it is in use by another program"
            else:
                reason = os.strerror(en) if isinstance(en, int) else str(e)
            raise BenchtoolError(f"cannot open serial port {self.port}: {reason}") from e
        self._t_open = time.monotonic()

    def _is_open(self) -> bool:
        return self._ser is not None

    def _close(self) -> None:
        self._ser.close()

    # --- reading -----------------------------------------------------------------------------
    def _read_chunk(self) -> bytes:
        ser = self._ser
        try:
            fd = ser.fileno()
        except Exception:
            fd = None
        if fd is not None and os.name == "posix":
            try:
                r, _, _ = select.select([fd], [], [], self.read_timeout_s)
            except (OSError, ValueError) as e:
                raise _Disconnected(f"select failed: {e}") from e
            if not r:
                return b""
            if self.coalesce_s:
                time.sleep(self.coalesce_s)  # let a few frames gather: fewer, larger reads
            try:
                data = os.read(fd, 1 << 16)
            except BlockingIOError:
                return b""
            except InterruptedError:
                return b""
            except OSError as e:
                raise _Disconnected(f"read failed: {e.strerror or e}") from e
            if not data:
                raise _Disconnected("closed or unplugged")
            return data
        try:  # pragma: no cover - non-POSIX fallback
            n = ser.in_waiting
            return ser.read(n if n else 1)
        except (serial.SerialException, OSError) as e:
            raise _Disconnected(str(e)) from e

    def _poll(self) -> int:
        try:
            data = self._read_chunk()
        except _Disconnected as e:
            raise DeviceGone(f"serial port {self.port} disconnected ({e}) after {self.bytes_read} B received") from e
        self._record(data)
        return len(data)


# --- the record command ------------------------------------------------------------------------

def cli_record(args) -> int:
    from ..capture import CaptureWriter, open_capture
    from ..summary import format_summary, summarize
    from ..profiles import validate_serial

    if args.serial is not None:
        validate_serial(args.serial)
    if args.duration is not None and not args.duration > 0:
        raise BenchtoolError(f"--duration must be a positive number of seconds, not {args.duration}")
    out = args.out
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise BenchtoolError(f"capture directory exists and is not empty: {out} (choose a new directory)")

    src = SerialSource(args.port, args.baud)
    src.open()  # before creating the directory: a bad port leaves nothing behind
    tty = sys.stdout.isatty()
    try:
        cw = CaptureWriter(out, {"procedure": "record", "serial": args.serial, "port": args.port,
                                 "baud": args.baud, "duration_s": args.duration})
    except BaseException:
        src._ser.close()
        raise
    src.capture = cw
    print(f"recording {args.port} into {out}" + (f" for {args.duration:g} s" if args.duration else " (Ctrl+C to stop)"),
          flush=True)
    outcome, reason, interrupted = "pass", None, False
    last_print = 0.0
    final = None
    t0 = time.monotonic()
    with cw:
        src.start()
        try:
            while True:
                try:
                    upd = src.updates.get(timeout=0.2)
                except queue.Empty:
                    upd = None
                now = time.monotonic()
                if upd is not None and upd.final:
                    final = upd
                    break
                if now - last_print >= 1.0:
                    line = src.stats().line()
                    print(("\r" + line + "\x1b[K") if tty else line, end="" if tty else "\n", flush=True)
                    last_print = now
                if args.duration is not None and now - t0 >= args.duration:
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            src.stop()
            if tty:
                print()
        st = src.stats()
        if final is None:  # drain: the thread's last update
            while True:
                try:
                    u = src.updates.get_nowait()
                except queue.Empty:
                    break
                if u.final:
                    final = u
        if src.status in (STATUS_DISCONNECTED, STATUS_ERROR):
            outcome, reason = "fail", src.message
        elif st.frames == 0:
            outcome, reason = "fail", f"no frames received from {args.port} in {st.elapsed_s:.1f} s"
        elif interrupted and args.duration is not None:
            outcome, reason = "aborted", "interrupted before the duration"
        elif interrupted:
            reason = "stopped by the operator"
        cw.end(outcome, **({"reason": reason} if reason else {}))
    print(format_summary(summarize(open_capture(out))))
    if outcome == "fail":
        raise BenchtoolError(f"{reason}; capture kept in {out} (outcome fail)")
    return 130 if outcome == "aborted" else 0
