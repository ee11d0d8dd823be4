"""``benchtool session``: the guided calibration of one unit, live on a bridge or on the simulator.

Sources: ``--simulate`` streams the built-in simulated ADIS16405 on a pseudo-terminal (its
simulated hand performs each track when it is started) and reads it with the serial source, like a
real port; ``--port DEVICE`` opens a bridge (any spec :func:`benchtool.sources.open_source`
takes); with neither, the serial ports found are listed (with their USB ids) and, on a terminal,
the operator picks one.

Modes: the terminal UI (Textual; imported only here, for this mode), or ``--auto``: headless, no
operator: every step proceeds on its own, the simulated hand moves by itself, a real device's
tracks wait for motion and time out. Either way the capture goes under ``--captures`` and the
profile under ``--profiles``.

Exit status: 0 pass, 1 fail, 130 aborted (Ctrl+C, quit), 2 errors (bad arguments, no source).
"""

from __future__ import annotations

import datetime as _dt
import os
import signal
import sys
import threading
from pathlib import Path

from . import BenchtoolError
from .capture import CaptureWriter
from .procedure import Engine, SimulatedHand, load_procedure

EXIT = {"pass": 0, "fail": 1, "aborted": 130}


# --- sources -------------------------------------------------------------------------------------


class SimBench:
    """The simulated sensor on a pty, read by a SerialSource, with unplug / replug for tests:
    :meth:`unplug` closes the pty (the reader sees the port vanish); :meth:`open_source` (the
    engine's reconnect) streams the same sensor on a new pty, as if the bridge were plugged back."""

    def __init__(self, *, seed: int = 0, speed: float = 1.0, serial: str | None = None, baud: int = 921600,
                 sensor=None, tx_buffer_s: float | None = None, **sensor_kw) -> None:
        from .sources.simulated.pty import PtySimulator

        if not speed > 0:
            raise BenchtoolError("--speed must be > 0")
        self.speed = float(speed)
        self.baud = baud
        # At real time the simulated bridge buffers a quarter of a second, like a real one (a host
        # that stops reading for longer loses frames). Time-compressed runs are demos and tests on
        # shared machines, where a busy CPU can hold the reader off for seconds: their bridge
        # buffers five seconds of wall time (a few MB at 60x).
        self.tx_buffer_s = (0.25 if self.speed <= 1.0 else 5.0) if tx_buffer_s is None else float(tx_buffer_s)
        self.sim = PtySimulator(sensor, seed=seed, speed=speed, serial=serial, tx_buffer_s=self.tx_buffer_s,
                                **sensor_kw)
        self.sensor = self.sim.sensor
        self.sims = [self.sim]

    @property
    def port(self) -> str:
        return self.sim.port

    def open_source(self, capture, on_batch, **kw):
        """A started SerialSource on the current pty (a new pty if the last one was unplugged)."""
        from .sources.serial_source import SerialSource
        from .sources.simulated.pty import PtySimulator

        if self.sim._closed:
            self.sim = PtySimulator(self.sensor, speed=self.speed, tx_buffer_s=self.tx_buffer_s)
            self.sims.append(self.sim)
        # time-compressed streams carry `speed` times the bytes: read the pty without the
        # serial source's 5 ms coalescing pause, which caps a pty at about 25x real time
        kw.setdefault("coalesce_s", 0.005 if self.speed <= 4 else 0.0005)
        src = SerialSource(self.sim.port, self.baud, capture_writer=capture, on_batch=on_batch, **kw)
        src.start()
        self.sim.start()
        return src

    def unplug(self, at_sample: int | None = None) -> None:
        """Pull the cable: now, or when the sensor reaches sample ``at_sample`` (the samples before
        it still reach the host: :meth:`PtySimulator.unplug_at`)."""
        if at_sample is None:
            self.sim.stop()
        else:
            self.sim.unplug_at(at_sample)

    def stop(self) -> None:
        for s in self.sims:
            s.stop()


def _port_line(p: dict) -> str:
    bits = [p["device"]]
    if p.get("vid_pid"):
        bits.append(f"[{p['vid_pid']}]")
    for k in ("description", "manufacturer", "serial_number"):
        v = p.get(k)
        if v and v != "n/a" and v != p["device"]:
            bits.append(str(v))
    return " ".join(bits)


def choose_port(auto: bool, stdin=None, stdout=None) -> str | None:
    """With no source given: list the serial ports; ask on a terminal, else a one-line error.
    Returns a port path, or None for the simulator."""
    from .sources.serial_source import list_ports

    stdin = stdin or sys.stdin
    stdout = stdout or sys.stdout
    try:
        ports = list_ports()
    except BenchtoolError:
        ports = []
    found = "; ".join(_port_line(p) for p in ports) if ports else "no serial ports found"
    if auto or not (hasattr(stdin, "isatty") and stdin.isatty()):
        raise BenchtoolError(f"no sensor given: pass --port DEVICE or --simulate ({found})")
    print("benchtool session: which sensor?", file=stdout)
    for i, p in enumerate(ports, 1):
        print(f"  {i}. {_port_line(p)}", file=stdout)
    print("  s. the built-in simulated ADIS16405", file=stdout)
    while True:
        print("port number, device path, s or q: ", end="", file=stdout, flush=True)
        ans = stdin.readline()
        if not ans:
            raise BenchtoolError("no sensor chosen")
        ans = ans.strip()
        if ans in ("q", "quit"):
            raise KeyboardInterrupt
        if ans in ("s", "sim", "simulate"):
            return None
        if ans.isdigit() and 1 <= int(ans) <= len(ports):
            return ports[int(ans) - 1]["device"]
        if ans and (os.path.exists(ans) or ":" in ans):
            return ans
        print(f"  not a choice: {ans!r}", file=stdout)


def _capture_dir(base: Path, serial: str | None) -> Path:
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    name = f"{stamp}-{serial or 'session'}"
    p = base / name
    k = 2
    while p.exists():
        p = base / f"{name}-{k}"
        k += 1
    return p


# --- headless progress ---------------------------------------------------------------------------


class _Printer:
    """The --auto log: one line per step outcome and track attempt (with the σ so far and the
    advice after an accepted track), and link problems."""

    def __init__(self, out=None) -> None:
        self.out = out or sys.stdout
        self.logged = 0
        self.problem = None
        self.lock = threading.Lock()

    def _p(self, s: str) -> None:
        print(s, file=self.out, flush=True)

    def __call__(self, st) -> None:
        with self.lock:
            new = st.log_count - self.logged
            entries = list(st.log)[-new:] if new > 0 else []
            self.logged = st.log_count
            for en in entries:
                self._p(f"[{en['t_s']:7.1f} s] {en['title']}: {en['outcome'].upper()}  {en['message']}")
                for n in en["notes"]:
                    self._p(f"{'':12}{n}")
                if en["step"] == "tracks" and en["outcome"] != "fail" and st.advice:
                    sig = st.advice.get("sigmas") or []
                    det = [f"{lab} {('%.0f ppm' % (s * 1e6)) if s is not None else 'undetermined'}"
                           for lab, s, _ in sig[3:6]]
                    self._p(f"{'':12}σ now: {', '.join(det)}; {st.advice.get('text')}")
            if st.link_problem != self.problem:
                self.problem = st.link_problem
                if st.link_problem:
                    what = "RECORDING STOPPED" if st.link_problem.startswith("Recording stopped:") else "LINK"
                    text = st.link_problem.removeprefix("Recording stopped: ")
                    self._p(f"[{st.sample_time_s:7.1f} s] {what}: {text}")


# --- the command ---------------------------------------------------------------------------------


def _option_value(text: str):
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def source_options(args) -> dict:
    """Source keyword options from ``--source-option KEY=VALUE`` (repeatable) and ``--fx3-firmware``."""
    opts = {}
    for item in getattr(args, "source_option", None) or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip().isidentifier():
            raise BenchtoolError(f"--source-option takes KEY=VALUE (e.g. trigger=hrtimer0), not {item!r}")
        opts[key.strip()] = _option_value(value.strip())
    if getattr(args, "fx3_firmware", None):
        opts["firmware"] = args.fx3_firmware
    return opts


def procedure_for(args):
    """The procedure of ``--procedure``, with ``--run NAME``'s static duration (one of the
    procedure's ``[noise.runs]``: adis16405-noise.toml's 1h, 3h, overnight)."""
    proc = load_procedure(getattr(args, "procedure", None))
    run = getattr(args, "run", None)
    if run:
        runs = (proc.extra.get("noise") or {}).get("runs") or {}
        if run not in runs:
            offered = ", ".join(runs) if runs else "none (the procedure has no [noise.runs] table)"
            raise BenchtoolError(f"--run {run}: not a run of procedure {proc.name} (offered: {offered})")
        proc = proc.replace(static={"duration_s": float(runs[run])})
    return proc


def cli_session(args) -> int:
    from .profiles import validate_serial

    proc = procedure_for(args)
    serial = getattr(args, "serial", None)
    if serial is not None:
        validate_serial(serial)
    auto = bool(getattr(args, "auto", False))
    speed = float(getattr(args, "speed", None) if getattr(args, "speed", None) is not None else 1.0)
    if not speed > 0:
        raise BenchtoolError("--speed must be > 0")
    port = getattr(args, "port", None)
    simulate = bool(getattr(args, "simulate", False))
    if not simulate and port is None:
        chosen = choose_port(auto)
        if chosen is None:
            simulate = True
        else:
            port = chosen
    captures = Path(getattr(args, "captures", "captures") or "captures")
    profiles = Path(getattr(args, "profiles", "profiles") or "profiles")
    # before any work: can the capture and the profile be written at all? (a session that finds
    # out at its end that it cannot save has wasted the operator's time)
    from .safeio import check_writable_dir

    check_writable_dir(captures, "--captures")
    check_writable_dir(profiles, "--profiles")
    baud = int(getattr(args, "baud", 921600) or 921600)
    seed = int(getattr(args, "seed", 0) or 0)
    src_opts = source_options(args)

    bench = SimBench(seed=seed, speed=speed, serial=serial, baud=baud) if simulate else None
    label = bench.port if bench else port
    meta = {"procedure": proc.name, "serial": serial, "source": "simulated" if simulate else port,
            "speed": speed if simulate else 1.0, "mode": "auto" if auto else "interactive"}
    if simulate:
        meta.update(seed=seed, simulator_port=bench.port)
    try:
        capture = CaptureWriter(_capture_dir(captures, serial), metadata=meta, background_sync=True)
    except BaseException:
        if bench:
            bench.stop()
        raise
    hand = SimulatedHand(bench.sim, proc.simulate.tracks, sync=auto) if bench else None

    def reconnect(engine):
        if bench is not None:
            src = bench.open_source(capture, engine.source_callback())
            if hand is not None:
                hand.attach(bench.sim)
            engine.source_label = bench.port
            return src
        return open_real(engine)

    def open_real(engine):
        from .sources import open_source

        src = open_source(port, baud=baud, capture_writer=capture, on_batch=engine.source_callback(), **src_opts)
        src.start()
        return src

    engine = Engine(proc, capture, profiles_dir=profiles, serial=serial, hand=hand, auto=auto,
                    source_label=label, reconnect=reconnect)
    try:
        try:
            if bench is not None:
                engine.attach_source(bench.open_source(capture, engine.source_callback()), bench.port)
            else:
                engine.attach_source(open_real(engine), port)
        except BenchtoolError as e:
            engine.finish("aborted", f"could not open the sensor: {e}")
            raise
        if auto:
            return _run_auto(engine, bench, speed)
        return _run_tui(engine, bench, speed)
    finally:
        try:
            if not engine.finished.is_set():
                engine.finish("aborted", "the session ended without an outcome")
        finally:
            src = engine.source
            if src is not None:
                try:
                    src.stop()
                except Exception:
                    pass
            if bench is not None:
                bench.stop()
            if capture.outcome is None and not capture.closed:
                capture.end("aborted", reason="the session ended without an outcome")
            capture.close()


def _exit_code(engine) -> int:
    if engine.error is not None:
        print(f"benchtool session: internal error: {engine.error}", file=sys.stderr)
        return 2
    if getattr(engine, "write_fault", None):
        return 2  # an error (the capture could not be written), said once already
    return EXIT.get(engine.outcome or "aborted", 1)


def _run_auto(engine, bench, speed: float) -> int:
    out = sys.stdout
    printer = _Printer(out)
    engine.on_state = printer
    where = (f"simulated ADIS16405 {bench.sensor.serial} on {bench.port} at {speed:g}x" if bench
             else f"{engine.source_label}")
    print(f"benchtool session --auto: {engine.p.title}; {where}; capture {engine.capture.path}", file=out, flush=True)
    engine.start()
    try:
        while not engine.wait(0.2):
            pass
    except KeyboardInterrupt:
        engine.command("abort", reason="interrupted (Ctrl+C)")
        try:
            engine.wait(15.0)
        except KeyboardInterrupt:
            pass
    engine.join(5.0)
    st = engine.latest
    if getattr(engine, "write_fault", None):
        print(f"session aborted at the first failed write; the data so far is kept in {engine.capture.path}",
              file=sys.stderr, flush=True)
    elif engine.outcome == "pass":
        print(f"session pass: profile {engine.profile_path}; capture {engine.capture.path}", file=out, flush=True)
    else:
        print(f"session {engine.outcome}: {engine.end_reason or ''}; capture kept in {engine.capture.path}",
              file=out if engine.outcome == "aborted" else sys.stderr, flush=True)
    _ = st
    return _exit_code(engine)


def _run_tui(engine, bench, speed: float) -> int:
    from .tui.app import SessionApp  # Textual only for the interactive mode

    app = SessionApp(engine, simulated=bench is not None, speed=speed)
    prev = signal.getsignal(signal.SIGINT)
    try:
        app.run()
    finally:
        try:
            signal.signal(signal.SIGINT, prev)
        except (ValueError, TypeError):
            pass
    if not engine.finished.is_set():
        engine.command("abort", reason="the terminal UI was closed")
        engine.wait(10.0)
    engine.join(5.0)
    msg = engine.latest.message if engine.latest is not None else ""
    if getattr(engine, "write_fault", None):
        msg = engine.write_fault  # the one line: the file, the reason, the space left, what is kept
    print(msg or f"session {engine.outcome}",
          file=sys.stdout if engine.outcome != "fail" and not getattr(engine, "write_fault", None) else sys.stderr)
    return _exit_code(engine)


def run_session(procedure, *, bench=None, source=None, capture_dir, profiles_dir, serial=None, auto=True,
                on_state=None, sync: bool | None = None) -> Engine:
    """Programmatic use (tests, bench scripts): an engine wired to ``bench`` (a :class:`SimBench`)
    or a started ``source`` factory, not yet started. ``sync``: the simulated hand waits for the
    session (:class:`SimulatedHand`; default: with ``auto``); an operator-driven test sets it, so the
    session's samples do not depend on how fast the host runs the operator."""
    capture = CaptureWriter(capture_dir, metadata={"procedure": procedure.name, "serial": serial,
                                                   "source": "simulated" if bench else "serial"},
                            background_sync=True)
    hand = SimulatedHand(bench.sim, procedure.simulate.tracks, sync=auto if sync is None else sync) if bench else None

    def reconnect(engine):
        src = bench.open_source(capture, engine.source_callback())
        hand.attach(bench.sim)
        engine.source_label = bench.port
        return src

    engine = Engine(procedure, capture, profiles_dir=profiles_dir, serial=serial, hand=hand, auto=auto,
                    source_label=bench.port if bench else "", reconnect=reconnect if bench else None,
                    on_state=on_state)
    if bench is not None:
        engine.attach_source(bench.open_source(capture, engine.source_callback()), bench.port)
    return engine

