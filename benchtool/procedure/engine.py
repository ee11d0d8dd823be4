"""The step engine: runs a procedure against a source and a capture, knows nothing of any UI.

Driving it
    The source's reader thread posts :class:`~benchtool.sources.serial_source.SourceUpdate` s to
    :meth:`Engine.submit` (use :meth:`Engine.source_callback` as the source's ``on_batch``); an
    operator (a UI, or nobody with ``auto=True``) sends commands with :meth:`Engine.command`
    (``start``, ``next``, ``redo``, ``override`` (reason), ``extra``, ``serial`` (value), ``fail``,
    ``abort``, ``reconnect``). Both go into one queue, processed in order by :meth:`run` (a thread
    of its own with :meth:`start`), so the state machine is single-threaded. Without a thread,
    :meth:`handle_update` / :meth:`handle_command` / :meth:`tick` drive it synchronously (tests).

Watching it
    ``on_state(state)`` is called (in the engine's thread) with a :class:`SessionState` at most
    every ``emit_interval_s`` and at every change of step or status; :attr:`latest` is the newest.

Time
    Every duration of the procedure is sample time, from the bridge's ``t_us``: ``--speed X``
    compresses the whole procedure together with the simulated sensor. Only link timeouts are
    wall-clock time.

Samples
    The engine is a :class:`~benchtool.procedure.store.SampleStore`: the session's samples in
    memory (:meth:`batch` by absolute index, :meth:`release` of a long static step's head).

Record
    Each step writes ``step_start`` / ``step_end`` events (sample indices into the capture's
    decoded samples, the step's measurements in ``step_end``), operator ``input`` events,
    ``warning`` events and, at the end, the outcome (``pass``, ``fail``, ``aborted``).
"""

from __future__ import annotations

import collections
import queue
import threading
import time
import traceback

import numpy as np

from .. import BenchtoolError
from .state import FAILED, INTERRUPTED, RUNNING, STEP_TITLES, SessionState, Series, StepInfo
from .steps import STEP_CLASSES
from .store import SampleStore

STALLED, DISCONNECTED, STREAMING, WAITING, STOPPED, ERROR = (
    "stalled", "disconnected", "streaming", "waiting", "stopped", "error")
_BAD = (STALLED, DISCONNECTED, ERROR)


class _Decimator:
    """Fixed-count bins of the incoming samples for the live plots: per bin the mean time, the
    signed extreme of each gyro axis (so peaks show) and the mean temperature."""

    def __init__(self, bin_s: float, maxlen: int) -> None:
        self.bin_s = bin_s
        self.bin_n = 0
        self.t = collections.deque(maxlen=maxlen)
        self.g = collections.deque(maxlen=maxlen)
        self.gm = collections.deque(maxlen=maxlen)
        self.temp = collections.deque(maxlen=maxlen)
        self._rt = np.zeros(0)
        self._rg = np.zeros((0, 3))
        self._rT = np.zeros(0)

    def clear(self) -> None:
        self.t.clear()
        self.g.clear()
        self.gm.clear()
        self.temp.clear()
        self._rt, self._rg, self._rT = np.zeros(0), np.zeros((0, 3)), np.zeros(0)

    def feed(self, t_s: np.ndarray, g: np.ndarray, temp: np.ndarray, fs: float) -> None:
        if not self.bin_n:
            self.bin_n = max(1, int(round(self.bin_s * fs)))
        t = np.concatenate([self._rt, t_s]) if self._rt.size else t_s
        gg = np.concatenate([self._rg, g]) if self._rg.size else g
        T = np.concatenate([self._rT, temp]) if self._rT.size else temp
        B = self.bin_n
        nb = t.shape[0] // B
        if nb:
            e = nb * B
            tb = t[:e].reshape(nb, B).mean(axis=1)
            gb = gg[:e].reshape(nb, B, 3)
            idx = np.abs(gb).argmax(axis=1)
            ext = np.take_along_axis(gb, idx[:, None, :], axis=1)[:, 0, :]
            Tb = T[:e].reshape(nb, B).mean(axis=1)
            self.t.extend(tb.tolist())
            self.g.extend(ext.tolist())
            self.gm.extend(gb.mean(axis=1).tolist())  # the mean rate per bin: bias vs temperature
            self.temp.extend(Tb.tolist())
            t, gg, T = t[e:], gg[e:], T[e:]
        self._rt, self._rg, self._rT = t.copy(), gg.copy(), T.copy()

    def series_gyro(self, since_s: float | None = None) -> Series:
        if not self.t:
            return Series.empty(3)
        t = np.fromiter(self.t, float, len(self.t))
        g = np.asarray(self.g, float).reshape(-1, 3)
        if since_s is not None:
            k = int(np.searchsorted(t, since_s))
            t, g = t[k:], g[k:]
        return Series(t, g)

    def series_bias_temp(self) -> Series:
        """The mean gyro rate per bin (n, 3) against the bin's temperature (in ``t_s``): the bias
        vs temperature the warm-up panel draws while the sensor warms (the thermal fit's data)."""
        if not self.gm:
            return Series.empty(3)
        return Series(np.fromiter(self.temp, float, len(self.temp))[-len(self.gm):],
                      np.asarray(self.gm, float).reshape(-1, 3))

    def series_temp(self) -> Series:
        if not self.t:
            return Series.empty()
        return Series(np.fromiter(self.t, float, len(self.t)), np.fromiter(self.temp, float, len(self.temp)))


class Engine(SampleStore):
    def __init__(self, procedure, capture=None, *, profiles_dir="profiles", serial: str | None = None,
                 hand=None, auto: bool = False, source=None, source_label: str = "", reconnect=None,
                 on_state=None, emit_interval_s: float = 0.05, wall=time.monotonic,
                 link_timeout_s: float = 30.0) -> None:
        self.p = procedure
        self.capture = capture
        self.profiles_dir = profiles_dir
        self.serial_given = serial
        self.serial: str | None = None
        self.hand = hand
        self.auto = bool(auto)
        self.source = source
        self.source_label = source_label or (getattr(source, "port", "") if source is not None else "")
        self.reconnect_fn = reconnect
        self.on_state = on_state
        self.emit_interval_s = emit_interval_s
        self.wall = wall
        self.link_timeout_s = link_timeout_s
        self._q: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self.threaded = False
        self.finished = threading.Event()
        self.outcome: str | None = None
        self.end_reason: str | None = None
        self.error: BaseException | None = None
        self.profile_path = None
        self.profile: dict | None = None
        self.overrides: list = []
        self.warnings: collections.deque = collections.deque(maxlen=30)
        self.log: collections.deque = collections.deque(maxlen=50)
        self.log_count = 0
        self.latest: SessionState | None = None
        self.version = 0
        self._last_emit = -1e9
        self._dirty = True
        self._force = True
        self._pending: collections.deque = collections.deque()  # internal follow-ups (advance, redo)
        # --auto: the sample where the last step ended (a step's own end, not where the batch that
        # carried it ended): the next data-taking step starts there (see _goto)
        self.edge: int | None = None
        # data
        self._init_store()
        self.t_first_us: int | None = None
        self.t_last_us: int | None = None
        self.info = None
        self.gyro_range_dps = 300.0
        self.gaps: list = []  # [(absolute index, count)]
        self.dropped = 0
        self.link = None  # LinkStats of the current source
        self.link_status = WAITING
        self.link_problem: str | None = None
        self._source_alive = source is not None
        self._last_update_wall = wall()
        self._epoch = 0  # which source the updates come from (a reconnect starts a new one)
        self._epoch_started = False
        self._epoch_base = 0
        self._epoch_t0_us: int | None = None
        self._epoch_dropped = 0
        self._epoch_k0: int | None = None  # the hand's sensor index of this epoch's first sample
        self._auto_reconnect_at: float | None = None
        self._link_lost_at: float | None = None
        self._fast = _Decimator(0.05, 1600)  # gyro plot: 20 points per second of sample time, 80 s
        self._slow = _Decimator(0.5, 2400)  # temperature plot: 2 per second, 20 min
        # results shared between steps
        self.warmup_step: dict | None = None
        self.static_step: dict | None = None
        # the part of the static step the track checks and the fit read: all of it, or the last
        # hold_s of a long one (see StaticStep._complete_streamed)
        self.static_fit_step: dict | None = None
        self.static_mean_dps: np.ndarray | None = None
        self.static_field = None  # (mean field gauss, mean specific force g) of the static capture
        self.attitude_step: dict | None = None
        self.initial_attitude: dict | None = None
        self.accepted_tracks: list = []
        self.analysis = None
        # steps
        self.steps = [STEP_CLASSES[k](self) for k in procedure.step_keys]
        self.i_step = -1
        self._began = False

    def fit_static(self) -> dict | None:
        """The static step as the track checks and the fit read it."""
        return self.static_fit_step if self.static_fit_step is not None else self.static_step

    @property
    def fs(self) -> float:
        """Sample rate from the current source's timestamps (nominal until measured)."""
        n = self.n - self._epoch_base
        if self._epoch_t0_us is not None and self.t_last_us is not None and n > 10:
            dt = (self.t_last_us - self._epoch_t0_us) * 1e-6
            if dt > 0.2:
                return (n - 1 + self._epoch_dropped) / dt
        if self.info is not None:
            return float(self.info.nominal_rate_hz)
        return 819.2

    @property
    def sample_time_s(self) -> float:
        if self.t_first_us is None or self.t_last_us is None:
            return 0.0
        return (self.t_last_us - self.t_first_us) * 1e-6

    def rel_s(self, t_us) -> float:
        """Sample time (s) since the session's first sample."""
        return (float(t_us) - float(self.t_first_us or 0)) * 1e-6

    def dropped_between(self, a: int, b: int) -> int:
        return int(sum(c for i, c in self.gaps if a < i <= b))

    # --- the simulated hand's indices -------------------------------------------------------
    def sensor_to_index(self, k: int) -> int | None:
        """Map a simulated sensor's sample index to this session's sample index (None before the
        current source's first sample)."""
        if self._epoch_k0 is None:
            return None
        return self._epoch_base + (int(k) - self._epoch_k0) - self._epoch_dropped

    def index_to_sensor(self, i: int) -> int | None:
        """The inverse of :meth:`sensor_to_index`."""
        if self._epoch_k0 is None:
            return None
        return int(i) - self._epoch_base + self._epoch_k0 + self._epoch_dropped

    @property
    def sample_exact(self) -> bool:
        """Every step edge is a sample the data define (the end of the step before, a duration, a
        settled bin), never the sample a command or a batch happened to arrive at: with ``--auto``,
        and with a simulated hand that waits for the session (``SimulatedHand(sync=True)``: the
        simulated sensor stands still at each decision until the operator acts). The same seed then
        gives the same session, sample for sample, however fast the host runs it."""
        return self.auto or bool(getattr(self.hand, "sync", False))

    def hand_hold(self, i: int) -> None:
        """(sample-exact, simulated hand) The session's next decision falls at sample ``i`` (the end
        of the step being judged): the simulated sensor waits there, so the hand acts at that sample."""
        if self.hand is not None and self.sample_exact:
            k = self.index_to_sensor(i)
            if k is not None:
                self.hand.hold_at(k)

    def hand_release(self) -> None:
        if self.hand is not None and self.sample_exact:
            self.hand.release()

    # --- capture events ---------------------------------------------------------------------
    def event(self, event_kind: str, /, **fields) -> None:
        cw = self.capture
        if cw is None or cw.closed or cw.outcome is not None or getattr(cw, "fault", None) is not None:
            return
        fields.setdefault("sample", self.n)
        try:
            cw.event(event_kind, **fields)
        except (OSError, ValueError) as e:
            if getattr(cw, "fault", None) is not None:
                self.later(self.on_write_fault)
            else:
                self._warn(f"cannot write the capture's events: {e}", record=False)

    def update_meta(self, **fields) -> None:
        cw = self.capture
        if cw is None or cw.closed:
            return
        if getattr(cw, "fault", None) is not None:
            cw.meta.update(fields)  # kept in memory; nothing more is written after a write fault
            return
        try:
            cw.update_meta(**fields)
        except (OSError, ValueError) as e:
            if getattr(cw, "fault", None) is not None:
                self.later(self.on_write_fault)
            else:
                self._warn(f"cannot write the capture's metadata: {e}", record=False)

    write_fault: str | None = None  # the one message of a capture write fault (disk full, ...)

    def on_write_fault(self) -> None:
        """The capture could not be written (disk full, permission, read-only): recording stopped at
        the first failed write. Say so once, on screen (the banner: the file, the reason, the space
        left, what is kept), stop the source and end the session (outcome aborted); the data so far
        stays in the capture. Never reconnects: a new source would fail the same way."""
        if self.write_fault is not None or self.finished.is_set():
            return
        fault = getattr(self.capture, "fault", None)
        msg = f"Recording stopped: {fault}" if fault is not None else "Recording stopped: the capture cannot be written"
        self.write_fault = msg
        self.write_fault_at = time.monotonic()
        self.link_problem = msg
        self._auto_reconnect_at = None
        self.warnings.append(msg)
        cur = self.current
        if cur is not None:
            cur.interrupt("the capture cannot be written")
        reason = getattr(fault, "strerror", None) or "write failed"
        self.finish("aborted", f"recording stopped: the capture cannot be written ({reason})")

    def _warn(self, message: str, record: bool = True, **fields) -> None:
        self.warnings.append(message)
        if record:
            self.event("warning", message=message, step=self.current.key if self.current else None, **fields)
        self.changed(force=True)

    warn = _warn

    # --- driving ----------------------------------------------------------------------------
    def source_callback(self):
        """The ``on_batch`` for the current (or next) source: tags its updates with the epoch."""
        epoch = self._epoch

        def cb(upd) -> None:
            self._q.put(("u", epoch, upd))

        return cb

    def attach_source(self, source, label: str | None = None) -> None:
        """The (started) source whose updates come through :meth:`source_callback`."""
        self.source = source
        self._source_alive = True
        if label:
            self.source_label = label

    def submit(self, upd) -> None:
        self._q.put(("u", self._epoch, upd))

    def command(self, name: str, **kw) -> None:
        """Queue an operator command (thread-safe)."""
        self._q.put(("c", name, kw))

    def start(self) -> "Engine":
        self.threaded = True
        self._thread = threading.Thread(target=self.run, name="procedure-engine", daemon=True)
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    def wait(self, timeout: float | None = None) -> bool:
        return self.finished.wait(timeout)

    def run(self) -> None:
        """Process the queue until the session ends (the engine's thread)."""
        try:
            self.begin()
            while not self.finished.is_set():
                try:
                    item = self._q.get(timeout=0.05)
                except queue.Empty:
                    item = None
                n = 0
                while item is not None:
                    self._dispatch(item)
                    n += 1
                    if self.finished.is_set() or n >= 200:
                        break
                    try:
                        item = self._q.get_nowait()
                    except queue.Empty:
                        item = None
                self.tick()
        except BaseException as e:  # a bug: keep the capture, record it, end the session
            self.error = e
            tb = traceback.format_exc(limit=6)
            try:
                self._warn(f"engine error: {type(e).__name__}: {e}")
                self.event("warning", message="engine traceback", traceback=tb)
            except Exception:
                pass
            if not self.finished.is_set():
                self.finish("fail", f"internal error: {type(e).__name__}: {e}")

    def _dispatch(self, item) -> None:
        if item[0] == "u":
            self.handle_update(item[2], epoch=item[1])
        elif item[0] == "c":
            self.handle_command(item[1], **item[2])
        elif item[0] == "f":  # a worker's result
            item[1]()
        self._run_pending()

    def post(self, fn) -> None:
        """Run ``fn`` in the engine's thread (from a worker)."""
        if self.threaded:
            self._q.put(("f", fn))
        else:
            fn()
            self._run_pending()

    def later(self, fn) -> None:
        """Run ``fn`` after the current handler (avoids re-entrancy in step transitions)."""
        self._pending.append(fn)

    def _run_pending(self) -> None:
        k = 0
        while self._pending and k < 100:
            self._pending.popleft()()
            k += 1

    def begin(self) -> None:
        if self._began:
            return
        self._began = True
        from .analysis import preload

        preload()
        self.update_meta(procedure=self.p.name, procedure_file=self.p.path, procedure_definition=self.p.to_dict(),
                         auto=self.auto)
        self._goto(0)
        self._run_pending()
        self.emit(force=True)

    # --- updates ----------------------------------------------------------------------------
    def handle_update(self, upd, epoch: int | None = None) -> None:
        stale_epoch = epoch is not None and epoch != self._epoch
        self._last_update_wall = self.wall()
        if not stale_epoch and not self._epoch_started:
            self._epoch_started = True
            self._epoch_base = self.n  # after every sample of the previous source (queue order)
        for idx, info in upd.infos or ():
            self.info = info
            try:
                self.gyro_range_dps = float(info.gyro_range_dps)
            except Exception:
                pass
        for g in upd.gaps or ():
            self.gaps.append((self._epoch_base_for(epoch) + int(g.index), int(g.count)))
            self.dropped += int(g.count)
            if not stale_epoch:
                self._epoch_dropped += int(g.count)
        b = upd.batch
        if len(b):
            if not stale_epoch and self._epoch_t0_us is None:
                self._epoch_t0_us = int(b.t_us[0])
                if self.hand is not None:
                    self._epoch_k0 = self.hand.sensor_index(int(b.seq[0]), int(b.t_us[0]))
            if self.t_first_us is None:
                self.t_first_us = int(b.t_us[0])
            self.t_last_us = int(b.t_us[-1])
            self.gyro_range_dps = float(b.gyro_range_dps)
            i0, i1 = self._append(b)
            fs = self.fs
            ts = (b.t_us - self.t_first_us) * 1e-6
            self._fast.feed(ts, b.gyro_dps, b.temp_c, fs)
            self._slow.feed(ts, b.gyro_dps, b.temp_c, fs)
            cur = self.current
            if cur is not None and not stale_epoch:
                cur.on_data(i0, i1)
            self._dirty = True
        if not stale_epoch:
            self.link = upd.stats
            if upd.final:
                self._source_alive = False
            self._on_status(upd.status, upd.message)
        self._run_pending()
        self.emit()

    def _epoch_base_for(self, epoch) -> int:
        return self._epoch_base if epoch is None or epoch == self._epoch else self._epoch_base_prev

    _epoch_base_prev = 0

    def _on_status(self, status: str, message: str | None) -> None:
        prev = self.link_status
        if status == prev:
            return
        self.link_status = status
        if status == ERROR and getattr(self.capture, "fault", None) is not None:
            self.on_write_fault()  # not a link problem: no reconnect, one message
            return
        label = self.source_label or "the sensor"
        where = f" The capture so far is kept in {self.capture.path}." if self.capture is not None else ""
        if status in _BAD and prev not in _BAD and not self.finished.is_set() and not self._stopping:
            if status == STALLED:
                idle = getattr(self.link, "idle_s", 0.0) or 0.0
                what = f"No data from {label} for {idle:.1f} s: check the cable and the bridge's power."
                how = "r: reconnect and redo the step when it streams again."
            elif status == DISCONNECTED:
                what = f"{label} disconnected (unplugged?)."
                how = "Plug it back in, then r: reconnect and redo the step."
            else:
                what = f"Recording from {label} failed: {message}."
                how = "r: reconnect and redo the step."
            self.link_problem = f"{what}{where} {how}"
            self._link_lost_at = self.wall()
            self._warn(f"link lost: {what}", status=status)
            cur = self.current
            if cur is not None:
                cur.interrupt(f"link lost ({status})")
            if self.auto:
                self._auto_reconnect_at = self.wall() + (2.0 if status != STALLED else 5.0)
            self.changed(force=True)
        elif status == STREAMING and prev in _BAD:
            self.link_problem = None
            self._link_lost_at = None
            self._auto_reconnect_at = None
            self._warn(f"data from {label} resumed", record=True)
            cur = self.current
            if cur is not None and cur.status == INTERRUPTED:
                cur.message = "Data resumed. r: redo the step." if not self.auto else "Data resumed: redoing the step."
                if self.auto:
                    self.later(cur.redo)
            self.changed(force=True)

    _stopping = False

    # --- commands ---------------------------------------------------------------------------
    def handle_command(self, name: str, **kw) -> None:
        cur = self.current
        if self.finished.is_set():
            return
        if name == "abort":
            reason = kw.get("reason") or "aborted by the operator"
            self.event("input", action="abort", step=cur.key if cur else None, reason=reason)
            self.finish("aborted", reason)
            return
        if name == "fail":
            reason = kw.get("reason") or "ended as failed by the operator"
            self.event("input", action="fail", step=cur.key if cur else None, reason=reason)
            self.finish("fail", reason)
            return
        if name == "reconnect" or (name == "redo" and self.link_problem and not self._source_alive):
            self.reconnect()
            return
        if cur is None:
            return
        if name == "next" and cur.can_next():
            self.event("input", action="next", step=cur.key)
            self.advance()
        elif not cur.command(name, kw):
            self._warn(f"{name!r} does nothing at the {cur.title} step now", record=False)
        self._run_pending()
        self.changed(force=True)
        self.emit()

    def reconnect(self) -> bool:
        """Reopen the source (a new epoch of sample counting) and redo the interrupted step."""
        if self.reconnect_fn is None:
            self._warn("no way to reconnect this source", record=False)
            return False
        old = self.source
        self._stopping = True
        try:
            if old is not None:
                try:
                    old.stop()
                except Exception:
                    pass
        finally:
            self._stopping = False
        self._epoch_base_prev = self._epoch_base
        self._epoch += 1
        try:
            src = self.reconnect_fn(self)
        except BenchtoolError as e:
            self.link_problem = f"Cannot reconnect: {e}. r: try again, q: abort (the capture is kept)."
            self._warn(f"reconnect failed: {e}")
            return False
        self.event("input", action="reconnect", step=self.current.key if self.current else None)
        self.source = src
        self._source_alive = True
        self._epoch_started = False
        self._epoch_t0_us = None
        self._epoch_dropped = 0
        self._epoch_k0 = None
        self.link_status = WAITING
        self.link_problem = None
        self._link_lost_at = None
        self._last_update_wall = self.wall()
        self._fast.clear()
        self._fast.bin_n = 0
        self._warn(f"reconnected to {self.source_label}")
        cur = self.current
        if cur is not None and cur.status in (INTERRUPTED, RUNNING, FAILED):
            self.later(cur.redo)
        self._run_pending()
        self.changed(force=True)
        return True

    # --- steps ------------------------------------------------------------------------------
    @property
    def current(self):
        return self.steps[self.i_step] if 0 <= self.i_step < len(self.steps) else None

    def step(self, key: str):
        """The step ``key``, or None if this procedure does not run it."""
        return next((s for s in self.steps if s.key == key), None)

    def _goto(self, i: int) -> None:
        self.i_step = i
        st = self.current
        if st is not None:
            if not getattr(st, "holds_hand", False):
                self.hand_release()
            self.later(st.begin)
            if getattr(st, "from_edge", False):
                self.from_edge(st)
        self.changed(force=True)

    def from_edge(self, st) -> None:
        """(sample-exact, next) A data-taking step starts where the previous step (or its failed
        attempt) ended, inside the batch that carried that end: the samples after it go to the step
        at once. So every step's edges are sample indices the data define (a duration, a settled
        bin), not the batch timing."""
        def feed():
            if st is self.current and self.edge is not None and self.edge < self.n and st.status == RUNNING:
                st.on_data(self.edge, self.n)

        if self.sample_exact:
            self.later(feed)

    def goto(self, key: str) -> None:
        self._goto(next(i for i, s in enumerate(self.steps) if s.key == key))

    def advance(self) -> None:
        if self.i_step + 1 < len(self.steps):
            self._goto(self.i_step + 1)

    def step_done(self, step) -> None:
        """A step finished with pass or marginal (called by the step)."""
        self.changed(force=True)
        if self.auto and step is self.current:
            self.later(self._auto_next)

    def _auto_next(self) -> None:
        cur = self.current
        if cur is not None and cur.can_next():
            self.advance()

    def step_failed(self, step, message: str) -> None:
        self.changed(force=True)
        if self.auto and step is self.current:
            self.later(lambda: step.auto_failed(message) or self.finish("fail", f"{step.title}: {message}"))

    def log_step(self, step, outcome: str, message: str) -> None:
        """A step (or track attempt) ended: the session's log (for UIs and the --auto output)."""
        notes = [m.line() for m in step.ms.list() if m.outcome in ("marginal", "fail")]
        self.log.append({"t_s": self.sample_time_s, "step": step.key, "title": step.title, "outcome": outcome,
                         "message": message, "notes": notes})
        self.log_count += 1
        self.changed(force=True)

    def record_override(self, step, reason: str) -> None:
        rec = {"step": step.key, "reason": reason, "sample": self.n}
        self.overrides.append(rec)
        self.event("input", action="override", step=step.key, reason=reason)
        self._warn(f"{step.title}: overridden by the operator: {reason}")
        self.update_meta(overrides=list(self.overrides))

    def finish(self, outcome: str, reason: str | None = None) -> None:
        """End the session: close the open step, stop the source, record the outcome."""
        if self.finished.is_set():
            return
        cur = self.current
        if cur is not None:
            cur.close_open_event("fail" if outcome != "pass" else "pass", reason or outcome)
        self.hand_release()
        self.stop_source()
        self.outcome = outcome
        self.end_reason = reason
        cw = self.capture
        if cw is not None and cw.outcome is None and not cw.closed:
            fields = {"reason": reason} if reason else {}
            if self.profile_path is not None:
                fields["profile"] = str(self.profile_path)
            if self.overrides:
                fields["overrides"] = list(self.overrides)
            try:
                cw.end(outcome, **fields)
            except (OSError, ValueError) as e:
                self.warnings.append(f"cannot record the outcome: {e}")
        self.i_step = len(self.steps)
        self.finished.set()
        self.changed(force=True)
        self.emit(force=True)

    def stop_source(self) -> None:
        src = self.source
        if src is None or not self._source_alive:
            return
        self._stopping = True
        try:
            src.stop()
        except Exception:
            pass
        self._source_alive = False

    # --- time -------------------------------------------------------------------------------
    def tick(self) -> None:
        now = self.wall()
        cur = self.current
        if cur is not None:
            cur.on_tick()
        if (self._source_alive and self.link_status not in _BAD and not self.finished.is_set()
                and now - self._last_update_wall > 3.0 and self.source is not None):
            self._on_status(STALLED, "no updates from the source")  # the reader thread itself is stuck
        if self.auto and self._auto_reconnect_at is not None and now >= self._auto_reconnect_at:
            if self._link_lost_at is not None and now - self._link_lost_at > self.link_timeout_s:
                self.finish("fail", f"the link to {self.source_label} was lost and did not come back "
                                    f"within {self.link_timeout_s:g} s")
            elif self.reconnect_fn is not None and (not self._source_alive or self.link_status == STALLED):
                self._auto_reconnect_at = now + 2.0
                self.reconnect()
            else:
                self._auto_reconnect_at = now + 2.0
        self._run_pending()
        self.emit()

    # --- state ------------------------------------------------------------------------------
    def changed(self, force: bool = False) -> None:
        self._dirty = True
        if force:
            self._force = True

    def emit(self, force: bool = False) -> None:
        now = self.wall()
        force = force or self._force
        if not (force or (self._dirty and now - self._last_emit >= self.emit_interval_s)):
            return
        self._last_emit = now
        self._dirty = False
        self._force = False
        st = self.snapshot()
        self.latest = st
        if self.on_state is not None:
            try:
                self.on_state(st)
            except Exception as e:  # a watcher's bug must not stop the session
                self.warnings.append(f"state watcher failed: {type(e).__name__}: {e}")

    def snapshot(self) -> SessionState:
        self.version += 1
        cur = self.current
        infos = []
        for s in self.steps:
            status = s.bar_status()
            infos.append(StepInfo(s.key, STEP_TITLES[s.key], status, s.outcome_label()))
        link = {}
        if self.link is not None:
            L = self.link
            link = {"port": L.port, "status": L.status, "frames": L.frames, "rate_hz": L.rate_hz,
                    "crc_errors": L.crc_errors, "dropped": L.dropped, "bytes": L.bytes, "idle_s": L.idle_s}
        link["session_dropped"] = self.dropped
        link["label"] = self.source_label
        temp_now = self._fast.temp[-1] if self._fast.temp else None
        sat = 0.0
        if self._fast.g:
            recent = list(self._fast.g)[-10:]
            sat = float(np.abs(np.asarray(recent)).max()) / max(self.gyro_range_dps, 1.0)
        if cur is not None:
            since = cur.plot_since_s()
            window = cur.plot_window_s()
        else:
            since, window = None, 10.0
        if since is None:
            since = self.sample_time_s - window
        gyro = self._fast.series_gyro(since)
        base = dict(
            version=self.version, step=cur.key if cur is not None else "end",
            status=cur.status if cur is not None else ("finished" if self.finished.is_set() else "idle"),
            steps=tuple(infos), title=cur.title if cur is not None else "Finished",
            phase=cur.phase if cur is not None else "", instruction=cur.instruction if cur is not None else "",
            message=(cur.message if cur is not None else self._end_message()),
            countdown_s=cur.countdown_s if cur is not None else None,
            progress=cur.progress if cur is not None else None,
            measurements=tuple(cur.ms.list()) if cur is not None else (),
            commands=tuple(self.commands()), auto=self.auto, link=link, link_problem=self.link_problem,
            device=self.info.to_dict() if self.info is not None else None, serial=self.serial,
            existing_profile=self.step("identify").existing, sample_time_s=self.sample_time_s, samples=self.n,
            temp_c=temp_now, target_temp_c=float(self.p.warmup.target_temp_c), temp=self._slow.series_temp(),
            bias_temp=self._slow.series_bias_temp() if cur is not None and cur.key == "warmup" else Series.empty(3),
            gyro=gyro, gyro_range_dps=self.gyro_range_dps, gyro_window_s=window, saturation=sat,
            capture_path=str(self.capture.path) if self.capture is not None else "",
            warnings=tuple(self.warnings), outcome=self.outcome, finished=self.finished.is_set(),
            log=tuple(self.log), log_count=self.log_count,
            attitude=self.initial_attitude,
            allan=cur.live_allan_curve() if cur is not None and hasattr(cur, "live_allan_curve") else None,
        )
        tr = self.step("tracks")
        if tr is not None:
            base.update(tr.details())
        fit = self.step("fit")
        base["fit"] = fit.details_table if fit is not None else None
        base["save"] = self.step("save").details()
        if cur is not None and cur.key not in ("tracks",):
            base["peak_dps"] = 0.0
        return SessionState(**base)

    def _end_message(self) -> str:
        if self.outcome is None:
            return ""
        s = f"Session {self.outcome}"
        if self.end_reason and self.outcome != "pass":
            s += f": {self.end_reason}"
        if self.profile_path is not None:
            s += f". Profile {self.profile_path}"
        if self.capture is not None:
            s += f". Capture {self.capture.path}"
        return s + "."

    def commands(self) -> list:
        if self.finished.is_set():
            return []
        out = []
        cur = self.current
        if cur is not None:
            out += cur.commands()
            if cur.can_next() and "next" not in out:
                out.append("next")
        if self.link_problem and self.reconnect_fn is not None:
            out.append("reconnect")
        out.append("abort")
        return out
