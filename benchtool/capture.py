"""Capture session directories: writing them (crash-safe) and reading them back.

A session directory holds

- ``raw.bin``: the bytes exactly as received from the bridge, append-only. Every ``write`` goes
  straight to the OS (unbuffered), so a crash of this process loses nothing already written; the
  file is also ``fsync``'d at least once a second (power loss, kernel crash, unplugged disk).
- ``events.jsonl``: one JSON object per line (docs/architecture.md), each written in one ``write``
  and ``fsync``'d.
- ``meta.json``: who/what/when, replaced atomically (temp file, fsync, rename, fsync dir).

A bare byte dump (any file holding at least one valid frame) is also a capture, without events or
metadata. :func:`open_capture` reads both; :func:`benchtool.summary.summarize` is what
``benchtool inspect`` prints.

An imported recording (``benchtool import``: another IMU's data, not ADIS16405 words) is a session
directory with a second payload instead of ``raw.bin``:

- ``samples.npz``: float64 arrays ``t_s`` (N,), ``gyro_dps`` (N, 3), ``accel_g`` (N, 3) and
  optionally ``mag_gauss`` (N, 3), ``temp_c`` (N,), plus an optional bool ``saturated`` (N,);
- ``meta.json`` with ``format = "benchtool.imported/1"``, model, serial, the source files with their
  SHA-256, the mapping and units used;
- ``events.jsonl`` (may be empty).

It is written at once and atomically (:func:`write_imported`: a temporary directory renamed into
place). Its ``.decoded`` is a :class:`protocol.DecodedCapture` whose batch carries the physical
arrays (:meth:`SampleBatch.from_physical`), with no INFO frames; ``sha256()`` is that of
``samples.npz``.
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import json
import math
import os
import platform
import socket
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import BenchtoolError, __version__
from . import protocol

RAW_NAME = "raw.bin"
EVENTS_NAME = "events.jsonl"
META_NAME = "meta.json"
SAMPLES_NAME = "samples.npz"
IMPORTED_FORMAT = "benchtool.imported/1"
OUTCOMES = ("pass", "fail", "aborted")
SYNC_INTERVAL_S = 0.5  # raw.bin is fsync'd at least this often while bytes arrive (brief: >= 1/s)
PROBE_CHUNK_BYTES = 1 << 20


def utc_now_iso() -> str:
    """Current time, ISO 8601 UTC with microseconds, e.g. ``2024-05-01T12:00:00.123456+00:00``."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")


# --- durable file helpers (the one write policy: benchtool.safeio) ---------------------------

from .safeio import (WriteError, atomic_write, describe as _describe_write_error, fsync_dir,  # noqa: E402
                     set_new_file_mode, _umask, write_all as _write_all)


class CaptureWriteError(WriteError):
    """Writing a capture failed (disk full, permission, read-only filesystem): recording stopped
    at the first failed write. The message is one line naming the file, the reason, the space
    left and what is kept; ``errno`` the OS error."""

    def __init__(self, message: str, errno_: int | None, path) -> None:
        super().__init__(message, errno_, str(path))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (_dt.datetime, _dt.date)):
        return o.isoformat()
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "to_dict"):
        return o.to_dict()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --- writing ---------------------------------------------------------------------------------

class CaptureWriter:
    """Write one capture session directory.

    ``write(data)`` appends raw bytes (call it first with every chunk read, before decoding),
    ``event(kind, **fields)`` logs an event, ``update_meta(**fields)`` merges into meta.json,
    ``end(outcome)`` records the outcome. Use it as a context manager: leaving on an exception
    records outcome ``"aborted"``; nothing is ever deleted.

    Durability: raw bytes go to the OS on every ``write`` (a killed process loses nothing already
    written) and are fsync'd when ``sync_interval_s`` has passed since the last fsync, checked on
    every ``write`` and ``maybe_sync()``. A caller that cannot promise a call at least once a second
    passes ``background_sync=True`` (or calls :meth:`start_sync_thread`): a daemon thread then
    syncs every ``sync_interval_s`` until :meth:`close`.

    Thread safety: one thread may write bytes while others log events / update meta.
    ``samples``: a source sets it to the number of SAMPLE frames decoded so far; events logged
    without an explicit ``sample=`` then carry it (the architecture's ``"sample"`` field).

    Write faults (disk full, EACCES, EROFS, a yanked disk): the first failed write of raw bytes,
    an event or the metadata stops recording: it sets :attr:`fault` (a :class:`CaptureWriteError`
    whose one-line message names the file, the reason, the space left and what is kept) and raises
    it; every later ``write``/``event``/``update_meta`` raises the same fault at once without
    touching the disk. ``end`` and ``close`` never raise for I/O: after a fault they record what
    they still can. Leaving the ``with`` block normally re-raises a fault that ``end`` met.
    """

    def __init__(self, path: str | os.PathLike, metadata: dict | None = None, *,
                 sync_interval_s: float = SYNC_INTERVAL_S, background_sync: bool = False,
                 clock=time.monotonic) -> None:
        self.path = Path(path)
        p = self.path
        if p.exists():
            if not p.is_dir():
                raise BenchtoolError(f"capture path exists and is not a directory: {p}")
            if any(p.iterdir()):
                raise BenchtoolError(f"capture directory exists and is not empty: {p} (choose a new directory)")
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise WriteError(_describe_write_error(e, p, "nothing was written"), e.errno, str(p)) from e
        self.raw_path = p / RAW_NAME
        self.events_path = p / EVENTS_NAME
        self.meta_path = p / META_NAME
        self._clock = clock
        self.sync_interval_s = float(sync_interval_s)
        self._raw_lock = threading.Lock()
        self._log_lock = threading.Lock()
        self.fault: CaptureWriteError | None = None
        self.fault_at: float | None = None  # time.monotonic() of the first failed write
        self._raw_fd = self._ev_fd = -1
        try:
            self._raw_fd = os.open(self.raw_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_EXCL, 0o644)
            self._ev_fd = os.open(self.events_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_EXCL, 0o644)
        except OSError as e:
            for fd in (self._raw_fd, self._ev_fd):
                if fd >= 0:
                    os.close(fd)
            raise WriteError(_describe_write_error(e, p / RAW_NAME, f"nothing recorded; {p} is left as created"),
                             e.errno, str(p)) from e
        self.bytes_written = 0
        self.bytes_synced = 0
        self.events_written = 0
        self.samples: int | None = None
        self.outcome: str | None = None
        self.closed = False
        self._last_sync = self._clock()
        self._sync_stop = threading.Event()
        self._sync_thread: threading.Thread | None = None

        md = dict(metadata or {})
        self.meta: dict = {
            "format": "benchtool.capture/1",
            "tool_version": __version__,
            "procedure": md.pop("procedure", None),
            "serial": md.pop("serial", None),
            "device": md.pop("device", None),
            "host": socket.gethostname(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "started": utc_now_iso(),
        }
        self.meta.update(md)
        try:
            self._write_meta()
        except BaseException:
            os.close(self._raw_fd)
            os.close(self._ev_fd)
            raise
        fsync_dir(p)
        fsync_dir(p.parent)
        if background_sync:
            self.start_sync_thread()

    # faults
    def _fail(self, e: BaseException, path: Path) -> CaptureWriteError:
        """Record the first write fault (later ones return it unchanged)."""
        if self.fault is None:
            if isinstance(e, WriteError) and isinstance(e.__cause__, OSError):
                e = e.__cause__
            n = f", {self.samples} samples" if self.samples is not None else ""
            kept = (f"recording stopped; the capture so far ({self.bytes_written} B of raw data{n}, "
                    f"{self.events_written} events) is kept in {self.path}")
            err = getattr(e, "errno", None)
            self.fault_at = time.monotonic()
            self.fault = CaptureWriteError(_describe_write_error(e, path, kept) if isinstance(e, OSError)
                                           else f"cannot write {path}: {e}; {kept}", err, path)
        return self.fault

    def _check_writable(self) -> None:
        """Raise unless the capture takes writes: ValueError once closed, :attr:`fault` after a write
        fault (called with the file's lock held)."""
        if self.closed:
            raise ValueError(f"capture {self.path} is closed")
        if self.fault is not None:
            raise self.fault

    # raw bytes
    def write(self, data: bytes) -> None:
        """Append ``data`` to raw.bin exactly as given; fsync if one is due. After a write fault
        (see the class doc) raises :attr:`fault` without writing."""
        with self._raw_lock:
            self._check_writable()
            try:
                view = memoryview(bytes(data)) if data else None
                while view:
                    k = os.write(self._raw_fd, view)
                    self.bytes_written += k
                    view = view[k:]
                if self._clock() - self._last_sync >= self.sync_interval_s:
                    self._sync_locked()
            except OSError as e:
                raise self._fail(e, self.raw_path) from e

    def maybe_sync(self) -> bool:
        """fsync raw.bin if there is unsynced data and a sync is due; True if it synced."""
        with self._raw_lock:
            if self.closed or self.fault is not None or self._clock() - self._last_sync < self.sync_interval_s:
                return False
            try:
                return self._sync_locked()
            except OSError as e:
                raise self._fail(e, self.raw_path) from e

    def sync(self) -> None:
        """fsync raw.bin now (also what ``flush()`` does: writes are already unbuffered). After a
        fault: best effort, never raises."""
        with self._raw_lock:
            if not self.closed:
                try:
                    self._sync_locked(force=True)
                except OSError as e:
                    if self.fault is None:
                        raise self._fail(e, self.raw_path) from e

    flush = sync

    def _sync_locked(self, force: bool = False) -> bool:
        if self.bytes_synced == self.bytes_written and not force:
            return False  # nothing new: the next byte written is synced at once
        self._last_sync = self._clock()
        os.fsync(self._raw_fd)
        self.bytes_synced = self.bytes_written
        return True

    def start_sync_thread(self, interval_s: float | None = None) -> threading.Thread:
        """Sync raw.bin from a daemon thread every ``interval_s`` until :meth:`close`."""
        if self._sync_thread is not None:
            return self._sync_thread
        iv = self.sync_interval_s if interval_s is None else float(interval_s)

        def run() -> None:
            while not self._sync_stop.wait(iv):
                with self._raw_lock:
                    if self.closed or self.fault is not None:
                        return
                    try:
                        self._sync_locked()
                    except OSError as e:
                        self._fail(e, self.raw_path)
                        return

        self._sync_thread = threading.Thread(target=run, name=f"capture-sync:{self.path.name}", daemon=True)
        self._sync_thread.start()
        return self._sync_thread

    # events and metadata
    def event(self, event_kind: str, /, **fields) -> dict:
        """Append one event line (fsync'd): ``{"event": kind, "wall": <UTC ISO>, ...fields}``."""
        rec = {"event": str(event_kind), "wall": utc_now_iso()}
        if "sample" not in fields and self.samples is not None:
            rec["sample"] = int(self.samples)
        rec.update(fields)
        line = (json.dumps(rec, default=_json_default, ensure_ascii=False, allow_nan=True) + "\n").encode("utf-8")
        with self._log_lock:
            self._check_writable()
            try:
                _write_all(self._ev_fd, line)
                os.fsync(self._ev_fd)
            except OSError as e:
                raise self._fail(e, self.events_path) from e
            self.events_written += 1
        return rec

    def update_meta(self, **fields) -> dict:
        """Merge ``fields`` into meta.json (rewritten atomically). After a fault the fields are
        kept in memory and the fault is raised."""
        with self._log_lock:
            self.meta.update(fields)
            if self.fault is not None:
                raise self.fault
            self._write_meta()
            return dict(self.meta)

    def _write_meta(self) -> None:
        text = json.dumps(self.meta, default=_json_default, indent=2, ensure_ascii=False) + "\n"
        try:
            atomic_write(self.meta_path, text, kept=f"the previous {META_NAME} is unchanged")
        except OSError as e:
            raise self._fail(e, self.meta_path) from e

    def end(self, outcome: str, **fields) -> None:
        """Record the session's outcome (``pass``, ``fail`` or ``aborted``): an ``end`` event and
        ``ended``/``outcome`` in meta.json. Only the first call counts."""
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {', '.join(OUTCOMES)}, not {outcome!r}")
        if self.outcome is not None:
            return
        self.outcome = outcome
        if self.fault is not None:
            # Recording stopped at a write fault: try once to say so in meta.json (a full disk may
            # still take a small rename), never raise; the raw data and events so far are kept.
            self.meta.update(ended=utc_now_iso(), outcome=outcome, bytes=self.bytes_written,
                             write_fault=str(self.fault),
                             **({"samples": int(self.samples)} if self.samples is not None else {}))
            text = json.dumps(self.meta, default=_json_default, indent=2, ensure_ascii=False) + "\n"
            try:
                atomic_write(self.meta_path, text)
            except OSError:
                pass
            return
        try:
            self.sync()
            self.event("end", outcome=outcome, **fields)
            self.update_meta(ended=utc_now_iso(), outcome=outcome, bytes=self.bytes_written,
                             **({"samples": int(self.samples)} if self.samples is not None else {}))
        except CaptureWriteError:
            pass  # self.fault holds it; __exit__ re-raises it, a session reports it

    def close(self) -> None:
        """fsync and close the files (idempotent). Does not record an outcome."""
        self._sync_stop.set()
        if self._sync_thread is not None and self._sync_thread is not threading.current_thread():
            self._sync_thread.join(timeout=5)
        with self._raw_lock, self._log_lock:
            if self.closed:
                return
            self.closed = True
            for fd, path in ((self._raw_fd, self.raw_path), (self._ev_fd, self.events_path)):
                try:
                    os.fsync(fd)
                except OSError as e:
                    self._fail(e, path)
                finally:
                    os.close(fd)
        fsync_dir(self.path)

    def __enter__(self) -> "CaptureWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if self.outcome is None and not self.closed:
                if exc_type is not None:
                    self.end("aborted", reason=f"{exc_type.__name__}: {exc}".rstrip(": "))
                else:
                    self.end("aborted", reason="closed without an outcome")
        finally:
            self.close()
        if exc_type is None and self.fault is not None:
            raise self.fault


# --- reading ---------------------------------------------------------------------------------

@dataclass
class Capture:
    """A capture opened for reading: a session directory or a bare byte dump."""

    path: Path
    raw_path: Path
    is_session: bool
    meta: dict = field(default_factory=dict)
    events: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    _decoded: protocol.DecodedCapture | None = field(default=None, repr=False)
    kind: str = ""  # "session", "dump" or "imported" (set by open_capture)

    def __post_init__(self) -> None:
        if not self.kind:
            self.kind = "session" if self.is_session else "dump"

    @property
    def is_imported(self) -> bool:
        """An imported recording (samples.npz of physical arrays, not ADIS16405 frames)."""
        return self.kind == "imported"

    @property
    def decoded(self) -> protocol.DecodedCapture:
        """``protocol.decode_file(raw_path)``, computed once (``.batch``, ``.stats``, ``.infos``, ``.info``);
        for an imported recording its physical arrays (no INFO frames: ``.info`` is None)."""
        if self._decoded is None:
            self._decoded = read_imported(self.raw_path) if self.is_imported else protocol.decode_file(self.raw_path)
        return self._decoded

    @property
    def size_bytes(self) -> int:
        return self.raw_path.stat().st_size

    def sha256(self) -> str:
        """SHA-256 (hex) of the raw bytes, streamed."""
        h = hashlib.sha256()
        with open(self.raw_path, "rb") as f:
            for chunk in iter(functools.partial(f.read, 1 << 20), b""):
                h.update(chunk)
        return h.hexdigest()


def _is_index(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


# Fields of an event whose type the readers rely on: name -> (check, what it must be). A field may
# always be absent; a present one of the wrong type makes the line invalid (skipped, counted).
EVENT_FIELDS = {
    "event": (lambda v: isinstance(v, str) and v != "", "a non-empty string"),
    "sample": (lambda v: v is None or _is_index(v), "a sample index (an integer >= 0)"),
    "step": (lambda v: v is None or isinstance(v, str) or (isinstance(v, int) and not isinstance(v, bool)),
             "a step name (a string)"),
    "kind": (lambda v: v is None or isinstance(v, str), "a string"),
    "outcome": (lambda v: v is None or isinstance(v, str), "a string"),
    "wall": (lambda v: v is None or isinstance(v, str), "an ISO time string"),
    "message": (lambda v: v is None or isinstance(v, str), "a string"),
}


def event_problem(rec) -> str | None:
    """Why ``rec`` is not a usable event record (one phrase), or None."""
    if not isinstance(rec, dict):
        return f"not a JSON object but {type(rec).__name__}"
    if "event" not in rec:
        return "no 'event' field"
    for k, (ok, what) in EVENT_FIELDS.items():
        if k in rec and not ok(rec[k]):
            v = repr(rec[k])
            return f"'{k}' is {v if len(v) <= 40 else v[:37] + '...'}, not {what}"
    return None


def read_events(path: Path, warnings: list | None = None) -> list[dict]:
    """Events from an events.jsonl, each checked (:data:`EVENT_FIELDS`). A last line cut short by
    a crash is ignored; an unreadable or wrong-typed line elsewhere is skipped, and the skipped
    lines are counted in one warning naming the first few."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as e:
        if warnings is not None:
            warnings.append(f"{path.name} cannot be read ({e.strerror or e}); no events used")
        return []
    lines = data.split(b"\n")
    events, bad = [], []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        last = i == len(lines) - 1  # no newline after it: written partially when the writer died
        try:
            rec = json.loads(line.decode("utf-8"))
        except (ValueError, UnicodeDecodeError, RecursionError):
            if not last:
                bad.append(f"line {i + 1}: not JSON")
            continue
        why = event_problem(rec)
        if why:
            bad.append(f"line {i + 1}: {why}")
            continue
        events.append(rec)
    if bad and warnings is not None:
        more = f"; and {len(bad) - 3} more" if len(bad) > 3 else ""
        warnings.append(f"{path.name}: {len(bad)} bad line{'s' if len(bad) > 1 else ''} skipped "
                        f"({'; '.join(bad[:3])}{more})")
    return events


_STR, _NUM = (lambda v: isinstance(v, str), "a string"), (_is_num, "a number")
# meta.json fields the readers use: name -> (check, what); None is always allowed (not recorded).
META_FIELDS = {
    "format": _STR, "tool_version": _STR, "serial": _STR, "model": _STR, "host": _STR, "platform": _STR,
    "python": _STR, "started": _STR, "ended": _STR, "source": _STR, "mode": _STR, "reason": _STR,
    "procedure": (lambda v: isinstance(v, (str, dict)), "a string or a table"),
    "outcome": (lambda v: v in OUTCOMES, f"one of {', '.join(OUTCOMES)}"),
    "device": (lambda v: isinstance(v, dict), "an object"),
    "mapping": (lambda v: isinstance(v, dict), "an object"),
    "sources": (lambda v: isinstance(v, list), "a list"),
    "overrides": (lambda v: isinstance(v, list), "a list"),
    "bytes": (_is_index, "a byte count"), "samples": (_is_index, "a sample count"),
    "seed": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "gyro_range_dps": _NUM, "target_temp_c": _NUM, "speed": _NUM, "duration_s": _NUM,
    "has_mag": (lambda v: isinstance(v, bool), "true or false"),
    "has_temp": (lambda v: isinstance(v, bool), "true or false"),
}


def clean_meta(meta, name: str = META_NAME, warnings: list | None = None) -> dict:
    """``meta`` with every known field of the wrong type dropped (one warning naming them)."""
    if not isinstance(meta, dict):
        if warnings is not None:
            warnings.append(f"{name} is not a JSON object; ignored")
        return {}
    out, bad = {}, []
    for k, v in meta.items():
        chk = META_FIELDS.get(k)
        if chk is not None and v is not None and not chk[0](v):
            r = repr(v)
            bad.append(f"{k} = {r if len(r) <= 40 else r[:37] + '...'} is not {chk[1]}")
            continue
        out[k] = v
    if bad and warnings is not None:
        warnings.append(f"{name}: {len(bad)} field{'s' if len(bad) > 1 else ''} of the wrong type ignored "
                        f"({'; '.join(bad[:4])}{'; ...' if len(bad) > 4 else ''})")
    return out


def read_meta(path: Path, warnings: list | None = None) -> dict:
    """meta.json, its known fields type-checked (:func:`clean_meta`); {} with a warning if it is
    missing, unreadable or not an object."""
    try:
        text = path.read_text("utf-8")
    except FileNotFoundError:
        if warnings is not None:
            warnings.append(f"no {path.name}")
        return {}
    except (OSError, UnicodeDecodeError) as e:
        if warnings is not None:
            warnings.append(f"{path.name} is unreadable ({getattr(e, 'strerror', None) or e}); ignored")
        return {}
    try:
        meta = json.loads(text)
    except (ValueError, RecursionError) as e:
        if warnings is not None:
            warnings.append(f"{path.name} is unreadable ({e}); ignored")
        return {}
    return clean_meta(meta, path.name, warnings)


def open_capture(path: str | os.PathLike) -> Capture:
    """Open a session directory or a bare byte dump; :class:`BenchtoolError` if it is neither."""
    p = Path(path)
    if not p.exists():
        raise BenchtoolError(f"no such capture: {p}")
    if p.is_dir():
        raw = p / RAW_NAME
        imported = not raw.is_file() and (p / SAMPLES_NAME).is_file()
        if imported:
            raw = p / SAMPLES_NAME
        if not raw.is_file():
            raise BenchtoolError(f"not a capture directory: {p} (no {RAW_NAME} or {SAMPLES_NAME})")
        warnings: list = []
        meta = read_meta(p / META_NAME, warnings)
        events = read_events(p / EVENTS_NAME, warnings)
        if imported and meta.get("format") != IMPORTED_FORMAT:
            warnings.append(f"{META_NAME} does not say format {IMPORTED_FORMAT!r}; reading {SAMPLES_NAME} anyway")
        return Capture(p, raw, True, meta, events, warnings, kind="imported" if imported else "session")
    if not p.is_file():
        raise BenchtoolError(f"not a capture: {p} (not a regular file or directory)")
    return _open_dump(p)


def _open_dump(p: Path) -> Capture:
    size = p.stat().st_size
    dec = protocol.Decoder()
    found = False
    with open(p, "rb") as f:
        while not found:
            chunk = f.read(PROBE_CHUNK_BYTES)
            if not chunk:
                break
            dec.feed(chunk)
            found = dec.stats.frames + dec.stats.info_frames > 0
    if not found:
        dec.finish()
        if dec.stats.frames + dec.stats.info_frames == 0:
            raise BenchtoolError(f"not a capture: {p} (no valid frames in {size} bytes)")
    return Capture(p, p, False)


# --- imported recordings (physical arrays) -----------------------------------------------------

IMPORTED_ARRAYS = {"t_s": 1, "gyro_dps": 3, "accel_g": 3, "mag_gauss": 3, "temp_c": 1, "saturated": 1}
IMPORTED_REQUIRED = ("t_s", "gyro_dps", "accel_g")


def _check_imported_arrays(arrays: dict, where: str) -> int:
    for k in IMPORTED_REQUIRED:
        if k not in arrays:
            raise BenchtoolError(f"{where}: no {k} array")
    n = int(np.shape(arrays["t_s"])[0]) if np.ndim(arrays["t_s"]) == 1 else -1
    if n < 0:
        raise BenchtoolError(f"{where}: t_s must be one-dimensional")
    for k, v in arrays.items():
        if k not in IMPORTED_ARRAYS:
            continue
        want = (n,) if IMPORTED_ARRAYS[k] == 1 else (n, 3)
        if np.shape(v) != want:
            raise BenchtoolError(f"{where}: {k} has shape {np.shape(v)}, expected {want}")
        if k != "saturated" and np.asarray(v).dtype.kind not in "fiu":
            raise BenchtoolError(f"{where}: {k} is not numeric")
    t = np.asarray(arrays["t_s"], float)
    if n and not np.all(np.isfinite(t)):
        raise BenchtoolError(f"{where}: t_s holds non-finite times")
    if n > 1 and not np.all(np.diff(t) > 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise BenchtoolError(f"{where}: time does not increase at sample {i + 1} ({t[i]!r} then {t[i + 1]!r} s)")
    return n


def read_imported(path: str | os.PathLike) -> protocol.DecodedCapture:
    """The :class:`protocol.DecodedCapture` of an imported recording's ``samples.npz``."""
    from .batch import SampleBatch

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise BenchtoolError(f"{path} is not a readable samples file: {e}") from e
    n = _check_imported_arrays(arrays, str(path))
    meta = {}
    mp = path.parent / META_NAME
    if mp.is_file():
        meta = read_meta(mp)
    rng = meta.get("gyro_range_dps") if isinstance(meta, dict) else None
    batch = SampleBatch.from_physical(arrays["t_s"], arrays["gyro_dps"], arrays["accel_g"], arrays.get("mag_gauss"),
                                      arrays.get("temp_c"),
                                      gyro_range_dps=float(rng) if isinstance(rng, (int, float)) else math.inf,
                                      saturated=arrays.get("saturated"))
    st = protocol.DecodeStats(frames=n, bytes_in=path.stat().st_size)
    if n > 2:
        dt = np.diff(batch.t_s)
        med = float(np.median(dt))
        big = dt > 1.5 * med
        st.dropped = int(np.maximum(np.rint(dt[big] / med) - 1, 0).sum()) if big.any() else 0
    st.saturated = int(batch.saturated.sum()) if n else 0
    return protocol.DecodedCapture(batch, st, [])


def write_imported(path: str | os.PathLike, arrays: dict, meta: dict, events: list | None = None) -> Path:
    """Write an imported recording as a capture directory, atomically: everything goes into a
    temporary directory beside ``path`` (fsync'd), which is then renamed into place. ``path`` must
    not exist or be an empty directory. ``arrays``: t_s, gyro_dps, accel_g [, mag_gauss, temp_c,
    saturated]; ``meta`` is merged into the standard fields (format, tool version, host, times)."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise BenchtoolError(f"capture path exists and is not a directory: {p}")
        if any(p.iterdir()):
            raise BenchtoolError(f"capture directory exists and is not empty: {p} (choose a new directory)")
    parent = p.parent
    if not parent.is_dir():
        raise BenchtoolError(f"cannot create capture directory {p}: {parent} does not exist")
    arrays = {k: (np.asarray(v, bool) if k == "saturated" else np.asarray(v, np.float64))
              for k, v in arrays.items() if v is not None}
    n = _check_imported_arrays(arrays, "imported data")
    now = utc_now_iso()
    md = {"format": IMPORTED_FORMAT, "tool_version": __version__, "host": socket.gethostname(),
          "platform": platform.platform(), "python": sys.version.split()[0], "started": now}
    md.update(meta)
    md.setdefault("samples", n)
    md.setdefault("ended", now)
    md.setdefault("outcome", "pass")
    tmp = Path(tempfile.mkdtemp(dir=parent, prefix=f".{p.name}.", suffix=".tmp"))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        # the arrays straight into the file, one after the other (no second copy in memory)
        fd = os.open(tmp / SAMPLES_NAME, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        for name, data in ((EVENTS_NAME, "".join(json.dumps(e, default=_json_default, ensure_ascii=False) + "\n"
                                                 for e in (events or [])).encode("utf-8")),
                           (META_NAME, (json.dumps(md, default=_json_default, indent=2, ensure_ascii=False)
                                        + "\n").encode("utf-8"))):
            fd = os.open(tmp / name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666 & ~_umask())
            try:
                _write_all(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(tmp)
        if p.exists():
            p.rmdir()  # empty (checked above)
        os.rename(tmp, p)
    except BaseException:
        for f in tmp.glob("*") if tmp.exists() else []:
            try:
                f.unlink()
            except OSError:
                pass
        try:
            tmp.rmdir()
        except OSError:
            pass
        raise
    fsync_dir(parent)
    return p


# --- steps ------------------------------------------------------------------------------------

def steps_from_events(events: list[dict]) -> list[dict]:
    """Pair step_start/step_end events: [{step, kind, start, end, outcome}] (sample indices; also
    under the names start_sample/end_sample; and ``gravity_only``, ``kept_by`` of a track the
    session kept gravity-only). A step the session never ended has end None."""
    steps, open_ = [], {}
    for ev in events:
        kind = ev.get("event")
        if kind == "step_start":
            rec = {"step": ev.get("step"), "kind": ev.get("kind"), "start": ev.get("sample"),
                   "end": None, "outcome": None}
            steps.append(rec)
            open_[ev.get("step")] = rec
        elif kind == "step_end":
            rec = open_.pop(ev.get("step"), None)
            if rec is None:
                rec = {"step": ev.get("step"), "kind": ev.get("kind"), "start": None, "end": None, "outcome": None}
                steps.append(rec)
            rec["end"] = ev.get("sample")
            rec["outcome"] = ev.get("outcome")
            for k in ("gravity_only", "kept_by"):  # a track kept gravity-only at a magnetic disturbance
                if k in ev:
                    rec[k] = ev[k]
    for rec in steps:
        rec["start_sample"], rec["end_sample"] = rec["start"], rec["end"]
    return steps
