"""Live streaming of the simulated sensor on a pseudo-terminal (:class:`PtySimulator`, ``benchtool stream``)."""

from __future__ import annotations

import errno
import os
import select
import sys
import threading
import time
import tty

import numpy as np

from ... import BenchtoolError
from ... import protocol
from .truth import SimTruth, TrackTruth
from .sensor import SimulatedADIS16405
from .session import queue_plan, session_plan


# --- live streaming on a pseudo-terminal -----------------------------------------------------

class PtySimulator:
    """The simulated sensor and bridge streaming live on a pseudo-terminal.

    ``start()`` opens nothing new: the pty pair exists from construction (``.port`` is the slave
    path, e.g. ``/dev/pts/5``); a writer thread generates samples paced by the wall clock (times
    ``speed``) in chunks of ``chunk_s`` and writes them to the master without blocking. Like a real
    bridge, frames that do not fit in its transmit buffer (``tx_buffer_s`` of output, at least
    8 KiB) while the host is not reading are dropped whole; the stream's seq numbers show the
    gap (``samples_dropped`` counts them). Hand commands are forwarded to the sensor under a lock.

    A hold (:meth:`hold_at`) stops the sample clock at a sensor sample until the session moves it or
    lets it go: the session's next decision falls there and the hand acts at that sample, however
    long the host takes to get there. It has no wall-clock timeout: letting a hold go after so many
    seconds would make the session's samples depend on how fast the host runs (a slow fit or a
    loaded machine would see the hand act elsewhere). While held, the bridge sends its INFO frame
    every ``keepalive_s`` of wall time: the link's liveness is a transport matter, judged in wall
    time by the reader's stall detector (1.5 s), as a real link's is; so the keepalive is wall time.
    """

    def __init__(self, sensor: SimulatedADIS16405 | None = None, *, seed: int = 0, speed: float = 1.0,
                 chunk_s: float = 0.02, tx_buffer_s: float = 0.25, duration_s: float | None = None,
                 keepalive_s: float = 0.5, **sensor_kw) -> None:
        if speed <= 0:
            raise ValueError("speed must be > 0")
        self.sensor = sensor if sensor is not None else SimulatedADIS16405(seed, **sensor_kw)
        self.speed = float(speed)
        self.chunk_s = float(chunk_s)
        self.duration_s = duration_s
        fs = self.sensor.sample_rate_hz
        self.tx_buffer_bytes = int(max(8192, tx_buffer_s * fs * self.speed * protocol.SAMPLE_FRAME_BYTES))
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self.done = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.samples_generated = 0
        self.samples_sent = 0  # sample frames accepted into the transmit buffer
        self.samples_dropped = 0
        self.bytes_written = 0
        self.error: BaseException | None = None
        self.keepalive_s = float(keepalive_s)
        self._hold: int | None = None  # sensor sample index the writer waits at (see hold_at)
        self.holds = 0  # holds reached (the writer waited at one)
        self._cut: int | None = None  # sensor sample the cable comes out at (see unplug_at)
        self.unplugged_at: float | None = None  # wall time (monotonic) the port closed at the cut

    def hold_at(self, k: int | None) -> None:
        """Generate up to sensor sample ``k`` (exclusive) and wait there; None: run freely.
        A ``k`` already generated holds nothing."""
        with self._lock:
            self._hold = None if k is None or int(k) <= self.sensor.samples else int(k)

    def unplug_at(self, k: int) -> None:
        """Pull the cable when the sensor reaches sample ``k``: the samples before it still reach
        the host, then the port closes (readers see it vanish; ``unplugged_at`` says when). A test
        that pulls it at a sample, not at a wall-clock moment, interrupts the same step however
        far ahead of the session the stream runs."""
        with self._lock:
            self._cut = int(k)

    @property
    def hold(self) -> int | None:
        """The sensor sample the writer waits at (None: it runs freely)."""
        with self._lock:
            return self._hold

    # hand commands (thread-safe)
    def start_track(self, **kw) -> TrackTruth:
        with self._lock:
            return self.sensor.start_track(**kw)

    def hold_still(self, duration_s: float) -> float:
        with self._lock:
            return self.sensor.hold_still(duration_s)

    def place_magnet(self, field_world_gauss, start_s: float | None = None, duration_s: float | None = None) -> None:
        with self._lock:
            self.sensor.place_magnet(field_world_gauss, start_s, duration_s)

    def turn(self, rotation_vector_deg, duration_s: float = 2.0) -> float:
        with self._lock:
            return self.sensor.turn(rotation_vector_deg, duration_s)

    def place(self, attitude) -> None:
        with self._lock:
            self.sensor.place(attitude)

    @property
    def busy(self) -> bool:
        with self._lock:
            return self.sensor.busy

    @property
    def time_s(self) -> float:
        with self._lock:
            return self.sensor.time_s

    def truth(self) -> SimTruth:
        with self._lock:
            return self.sensor.truth()

    # life cycle
    def start(self) -> "PtySimulator":
        if self._closed:
            raise RuntimeError("PtySimulator is closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"pty-sim:{self.port}", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop streaming and close the pty (readers then see end of file / hang-up)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        if not self._closed:
            self._closed = True
            for fd in (self._master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass

    close = stop

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until the stream ends by itself (``duration_s``); True if it has."""
        return self.done.wait(timeout)

    def __enter__(self) -> "PtySimulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # noqa: BLE001 - reported through .error
            self.error = e
        finally:
            self.done.set()

    def _write_some(self, pending: bytearray) -> bool:
        """One non-blocking write of ``pending`` to the master; False if the pty is full."""
        try:
            w = os.write(self._master, pending)
        except BlockingIOError:
            return False
        except OSError as e:
            if e.errno in (errno.EIO, errno.EAGAIN):
                return False
            raise
        if w <= 0:
            return False
        del pending[:w]
        self.bytes_written += w
        return True

    def _drain(self, pending: bytearray, deadline: float) -> None:
        """Write ``pending`` until it is empty or ``deadline`` (monotonic) passes, waiting for the
        pty to become writable in between (never blocking past the deadline)."""
        while pending and not self._stop.is_set():
            if self._write_some(pending):
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                select.select([], [self._master], [], min(left, 0.005))
            except (OSError, ValueError):
                return

    def _loop(self) -> None:
        sen = self.sensor
        fs = sen.sample_rate_hz
        pending = bytearray()
        wall0 = time.monotonic()
        k_start = sen.samples
        final = False
        held = False  # the writer is waiting at the current hold
        alive_at = 0.0  # wall time of the last keep-alive INFO frame while held
        while not self._stop.is_set():
            tick = time.monotonic()
            sim_s = (tick - wall0) * self.speed
            if self.duration_s is not None and sim_s >= self.duration_s:
                sim_s, final = self.duration_s, True
            with self._lock:
                due = k_start + int(sim_s * fs) - sen.samples
                hold = self._hold
                if hold is not None and not final and sen.samples >= hold:  # waiting at the hold
                    due = 0
                    k_start = sen.samples - int(sim_s * fs)  # the pace resumes from here: no burst
                    if not held:
                        held, alive_at = True, tick
                        self.holds += 1
                    elif tick - alive_at >= self.keepalive_s:
                        alive_at = tick
                        pending += sen.info_frame
                else:
                    held = False
                    if hold is not None and not final:
                        due = min(due, hold - sen.samples)
                if self._cut is not None:
                    due = min(due, self._cut - sen.samples)
                if due > 0:
                    data, ends, is_sample = sen.read_frames(due)
                else:
                    data = b""
                cut = self._cut is not None and sen.samples >= self._cut
            if data:
                self.samples_generated += int(is_sample.sum())
                room = self.tx_buffer_bytes - len(pending)
                nfit = int(np.searchsorted(ends, room, side="right"))
                if nfit:
                    pending += data[: int(ends[nfit - 1])]
                self.samples_sent += int(is_sample[:nfit].sum())
                self.samples_dropped += int(is_sample[nfit:].sum())
            if final or cut:
                # what the transmit buffer holds still goes out while the host keeps reading (a
                # loaded host may be seconds behind); a second without it taking a byte ends it
                while pending and not self._stop.is_set():
                    left = len(pending)
                    self._drain(pending, time.monotonic() + 1.0)
                    if len(pending) == left:
                        break
                if cut:
                    self.unplugged_at = time.monotonic()
                    self.stop()
                return
            deadline = tick + self.chunk_s
            self._drain(pending, deadline)
            left = deadline - time.monotonic()
            if left > 0:
                self._stop.wait(left)



def cli_stream(args) -> int:
    """``benchtool stream [--seed N] [--speed X] [--duration S]``: a paper-style session (warm-up,
    static, attitude, tracks, then still) streamed live on a pseudo-terminal."""
    from ...profiles import validate_serial

    speed = float(getattr(args, "speed", None) if getattr(args, "speed", None) is not None else 1.0)
    if not speed > 0:  # also nan
        raise BenchtoolError("--speed must be > 0")
    if getattr(args, "serial", None) is not None:
        validate_serial(args.serial)
    duration = getattr(args, "duration", None)
    tracks = int(getattr(args, "tracks", 3) or 3)
    sim = PtySimulator(seed=int(args.seed), speed=speed, duration_s=duration,
                       serial=getattr(args, "serial", None))
    sched = queue_plan(sim.sensor, session_plan(tracks, final_s=0.0))
    print(sim.port, flush=True)
    print(f"simulated ADIS16405 {sim.sensor.serial} streaming on {sim.port} at {speed:g}x real time "
          f"({sim.sensor.sample_rate_hz:.3f} Hz); record it with: benchtool record {sim.port} DIR",
          file=sys.stderr, flush=True)
    for st in sched:
        print(f"  {st['t_start_s'] / speed:7.1f} s - {st['t_end_s'] / speed:7.1f} s wall: {st['step']} ({st['kind']})",
              file=sys.stderr)
    print("  then still" + (f" until {duration / speed:.1f} s wall" if duration else "; Ctrl+C to stop"),
          file=sys.stderr, flush=True)
    sim.start()
    try:
        while not sim.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
    if sim.error is not None:
        raise BenchtoolError(f"stream failed: {sim.error}")
    print(f"streamed {sim.samples_sent} samples ({sim.samples_dropped} dropped: host not reading), "
          f"{sim.bytes_written} bytes, {sim.time_s:.1f} s simulated", file=sys.stderr)
    return 0
