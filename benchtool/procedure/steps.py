"""The steps of a bench session: Connect, Identify, Warm-up, Static, Attitude, Tracks, Fit, Save.

Each step is a small state machine driven by the engine: ``begin()``, ``on_data(i0, i1)`` (new
samples [i0, i1) of the session), ``on_tick()`` (wall clock, for link timeouts only) and
``command(name, kw)``. A step's status is one of pending, ready (waiting for ``start``), running,
done (waiting for ``next``), failed (``redo``, ``override`` where allowed, ``fail``), input
(waiting for the operator's typing) or interrupted (the link was lost: ``redo``).
"""

from __future__ import annotations

import hashlib
import math
import os
import threading

import numpy as np

from .. import BenchtoolError
from .. import attitude as att
from ..sensors import adis16405 as adis
from . import analysis as an
from .measure import FAIL, INFO, MARGINAL, PASS, Limit, Measurement, MeasurementSet, first_failure, worst
from .state import DONE, FAILED, INPUT, INTERRUPTED, PENDING, READY, RUNNING, STEP_TITLES


class StillMonitor:
    """Motion detection on non-overlapping windows (procedure [rest]).

    A window *moves* when a gyro axis's standard deviation or an accelerometer axis's standard
    deviation exceeds its threshold, or when its mean differs from the resting reference: by more
    than ``gyro_mean_dev_max_dps`` in rate or ``accel_mean_dev_max_g`` in specific force (a turn
    slow enough to look quiet still turns gravity in the body frame). The resting reference is
    ``ref`` when given (e.g. the static capture's mean), else the mean of the current *still run*:
    the consecutive windows that agree with each other. A moving window ends the run; a quiet one
    that disagrees with it starts a new run of its own. So the reference always comes from the
    last still stretch, never from windows of a motion that began slowly (their means drift away
    from the run and start runs of their own, which the next window ends again)."""

    def __init__(self, rest, fs: float, ref=None) -> None:
        self.r = rest
        self.W = max(8, int(round(rest.window_s * fs)))
        self.window_s = self.W / fs
        self.ref = None if ref is None else np.asarray(ref, float)
        self.accel_dev_max_g = float(getattr(rest, "accel_mean_dev_max_g", 0.006))
        self.reset()

    def reset(self) -> None:
        self._g = np.zeros((0, 3))
        self._a = np.zeros((0, 3))
        self._clear_run()
        self.last_reason: str | None = None

    def _clear_run(self) -> None:
        self.sum = np.zeros(3)
        self.asum = np.zeros(3)
        self.count = 0
        self.still_run = 0

    def seed(self, other: "StillMonitor") -> None:
        """Continue ``other``'s still run (its windows become this monitor's resting reference)."""
        self.sum, self.asum = other.sum.copy(), other.asum.copy()
        self.count = self.still_run = other.count

    @property
    def still_run_s(self) -> float:
        return self.still_run * self.window_s

    @property
    def run_mean_dps(self) -> np.ndarray | None:
        return self.sum / self.count if self.count else None

    def feed(self, b, stop: bool = True) -> str | None:
        """Feed samples; the reason of the first moving window, or None if all were still.
        ``stop``: stop at the first moving window (the rest of ``b`` is dropped), else judge every
        window (the still run then reflects the end of ``b``)."""
        if len(b) == 0:
            return None
        g = np.concatenate([self._g, b.gyro_dps]) if len(self._g) else b.gyro_dps
        a = np.concatenate([self._a, b.accel_g]) if len(self._a) else b.accel_g
        W = self.W
        nw = g.shape[0] // W
        self._g, self._a = g[nw * W:].copy(), a[nw * W:].copy()
        if nw == 0:
            return None
        G = g[: nw * W].reshape(nw, W, 3)
        A = a[: nw * W].reshape(nw, W, 3)
        gm, gs, am, asd = G.mean(axis=1), G.std(axis=1), A.mean(axis=1), A.std(axis=1)
        r = self.r
        first = None
        for w in range(nw):
            reason = None
            quiet = True
            if gs[w].max() > r.gyro_std_max_dps:
                reason = f"gyro noise {gs[w].max():.2f} °/s, still ≤ {r.gyro_std_max_dps:g} °/s"
                quiet = False
            elif asd[w].max() > r.accel_std_max_g:
                reason = (f"accelerometer noise {asd[w].max() * 1000:.0f} mg, still ≤ "
                          f"{r.accel_std_max_g * 1000:g} mg")
                quiet = False
            else:
                ref = self.ref if self.ref is not None else (self.sum / self.count if self.count else None)
                if ref is not None:
                    dev = float(np.abs(gm[w] - ref).max())
                    if dev > r.gyro_mean_dev_max_dps:
                        reason = (f"rate {dev:.2f} °/s off the resting mean, still ≤ "
                                  f"{r.gyro_mean_dev_max_dps:g} °/s")
                if reason is None and self.count:
                    adev = float(np.abs(am[w] - self.asum / self.count).max())
                    if adev > self.accel_dev_max_g:
                        reason = (f"gravity moved {adev * 1000:.0f} mg in the sensor's frame, still ≤ "
                                  f"{self.accel_dev_max_g * 1000:g} mg")
            if reason is not None:
                self._clear_run()
                self.last_reason = reason
                if quiet and self.ref is None:  # a quiet window that disagrees: a new run starts here
                    self.sum += gm[w]
                    self.asum += am[w]
                    self.count = self.still_run = 1
                if first is None:
                    first = reason
                if stop:
                    return first
                continue
            self.sum += gm[w]
            self.asum += am[w]
            self.count += 1
            self.still_run += 1
        return first


class Step:
    key = ""
    kind = ""
    overridable = False
    interruptible = True
    max_auto_redos = 0
    from_edge = False  # --auto: starts at the sample where the previous step ended (Engine._goto)
    holds_hand = False  # --auto: the simulated hand waits for this step's decisions (Engine.hand_hold)

    def __init__(self, engine) -> None:
        self.e = engine
        self.p = engine.p
        self.status = PENDING
        self.outcome: str | None = None
        self.overridden: str | None = None
        self.ms = MeasurementSet()
        self.message = ""
        self.instruction = ""
        self.phase = ""
        self.countdown_s: float | None = None
        self.progress: float | None = None
        self.attempt = 0
        self.auto_redos = 0
        self._open: str | None = None
        self._fail_end: dict | None = None

    @property
    def title(self) -> str:
        return STEP_TITLES[self.key]

    def keys(self, text: str) -> str:
        """An operator's key hint, left out in --auto (nobody to press it)."""
        return "" if self.e.auto else text

    def outcome_label(self) -> str | None:
        return "overridden" if self.overridden else self.outcome

    def bar_status(self) -> str:
        """The status the steps bar shows."""
        return self.status

    # plots
    def plot_since_s(self) -> float | None:
        return None

    def plot_window_s(self) -> float:
        return 10.0

    def details(self) -> dict:
        return {}

    # transitions
    def begin(self) -> None:
        raise NotImplementedError

    def on_data(self, i0: int, i1: int) -> None:
        pass

    def on_tick(self) -> None:
        pass

    def can_next(self) -> bool:
        return self.status == DONE

    def commands(self) -> list:
        c = []
        if self.status in (FAILED, INTERRUPTED):
            c.append("redo")
        if self.overridable and self.status == FAILED:
            c.append("override")
        if self.status == FAILED:
            c.append("fail")
        return c

    def command(self, name: str, kw: dict) -> bool:
        if name == "redo" and self.status in (FAILED, INTERRUPTED):
            self.e.event("input", action="redo", step=self.key)
            self.redo()
            return True
        if name == "override" and "override" in self.commands():
            reason = str(kw.get("reason") or "").strip()
            if not reason:
                self.message = "An override needs a reason (it goes into the record)."
                return True
            self.override(reason)
            return True
        return False

    def redo(self) -> None:
        self.close_open_event("redo", "redo")
        self.begin()

    def override(self, reason: str) -> None:
        self.overridden = reason
        self.e.record_override(self, reason)
        self.close_open_event("pass", reason="overridden by the operator", override=reason)
        self.status = DONE
        self.message = f"Overridden: {reason}"
        self.e.log_step(self, "overridden", self.message)
        self.e.step_done(self)

    def interrupt(self, reason: str) -> None:
        if self.status == RUNNING and self.interruptible:
            self.close_open_event("redo", reason)
            self.status = INTERRUPTED
            self.phase = ""
            self.countdown_s = None
            self.message = f"Interrupted: {reason}. The step will be redone."

    def auto_failed(self, message: str) -> bool:
        """In --auto, called when the step failed: retry (True) or give up (False)."""
        if self.auto_redos < self.max_auto_redos:
            self.auto_redos += 1
            self.e.warn(f"{self.title}: {message}; retrying ({self.auto_redos}/{self.max_auto_redos})")
            self.redo()
            return True
        return False

    # events
    def open_event(self, name: str, sample: int, **kw) -> None:
        self.close_open_event("redo", "restarted")
        self.e.event("step_start", step=name, kind=self.kind, sample=int(sample), **kw)
        self._open = name

    def close_open_event(self, outcome: str, reason: str | None = None, sample: int | None = None, **kw) -> None:
        """Write the open step's ``step_end``. A failed attempt's end (its sample, reason and
        measurements) is kept until the operator decides: ``redo`` (the attempt is superseded),
        ``pass`` (overridden) or ``fail`` (the session ends there)."""
        if self._open is None:
            return
        pend = self._fail_end or {}
        self._fail_end = None
        if sample is None:
            sample = pend.get("sample")
        fields = {"step": self._open, "kind": self.kind, "sample": int(self.e.n if sample is None else sample),
                  "outcome": outcome}
        if pend.get("reason") and outcome != "pass":
            fields["reason"] = pend["reason"]
            if reason and reason != pend["reason"]:
                fields["then"] = reason
        elif reason:
            fields["reason"] = reason
        if pend:
            fields["result"] = "fail"
        elif len(self.ms):
            fields["result"] = worst(self.ms)
        if len(self.ms):
            fields["measurements"] = [m.to_dict() for m in self.ms]
        for k, v in pend.items():
            if k not in ("sample", "reason"):
                fields.setdefault(k, v)
        fields.update(kw)
        self._open = None
        self.e.event("step_end", **fields)

    def finish_ok(self, message: str, sample: int | None = None, **kw) -> None:
        if sample is not None or self.from_edge:
            self.e.edge = int(self.e.n if sample is None else sample)  # the next step starts here
        self.outcome = worst(self.ms) if len(self.ms) else PASS
        self.status = DONE
        self.phase = ""
        self.countdown_s = None
        self.message = message
        self.close_open_event("pass", sample=sample, **kw)
        self.e.log_step(self, self.outcome, message)
        self.e.step_done(self)

    def finish_fail(self, message: str, sample: int | None = None, close: bool = True, **kw) -> None:
        self.outcome = FAIL
        self.status = FAILED
        self.phase = ""
        self.countdown_s = None
        self.message = message
        if close and self._open is not None:  # closed when the operator decides (see close_open_event)
            self._fail_end = {"sample": self.e.n if sample is None else int(sample), "reason": message, **kw}
        self.e.log_step(self, FAIL, message)
        self.e.step_failed(self, message)


# --- 1. Connect ----------------------------------------------------------------------------------


class ConnectStep(Step):
    key = "connect"
    kind = "connect"
    overridable = True
    max_auto_redos = 2

    def begin(self) -> None:
        e = self.e
        self.attempt += 1
        self.ms.clear()
        self.status = RUNNING
        self.t0_wall = e.wall()
        self.i_start = e.n
        self.t0_us = None
        self.dropped0 = e.dropped
        self.crc0 = getattr(e.link, "crc_errors", 0) if e.link is not None else 0
        self.progress = 0.0
        self.instruction = "Connect the bench bridge and power the sensor; benchtool only listens."
        self.message = f"Waiting for data from {e.source_label or 'the sensor'}…"
        self.open_event("connect", e.n, attempt=self.attempt)

    def on_data(self, i0: int, i1: int) -> None:
        if self.status != RUNNING:
            return
        e = self.e
        if self.t0_us is None:
            self.i_start = i0
            self.t0_us = e.t_us_at(i0)
        span = (e.t_last_us - self.t0_us) * 1e-6
        n = e.n - self.i_start
        need = self.p.connect.measure_s
        self.progress = min(1.0, span / need) if need > 0 else 1.0
        self.message = f"{n} samples received" + ("" if e.info is not None else "; waiting for an INFO frame")
        if span >= need and e.info is not None and n >= 2:
            # measured up to the first sample at measure_s (not the end of the batch that carried
            # it): the connect step ends at a sample the data define
            i_end = min(e.n, max(self.i_start + 2, e.index_at_time(self.t0_us + need * 1e6, self.i_start) + 1))
            self._evaluate((e.t_us_at(i_end - 1) - self.t0_us) * 1e-6, i_end - self.i_start, i_end)

    def _evaluate(self, span: float, n: int, i_end: int | None = None) -> None:
        e = self.e
        c = self.p.connect
        lim = c.limits
        info = e.info
        ms = self.ms
        ms.clear()
        warn = adis.check_prod_id(info.prod_id)
        ok = info.prod_id == c.expected_prod_id
        ms.add(Measurement.verdict("prod_id", f"0x{info.prod_id:04X}", PASS if ok else MARGINAL, label="PROD_ID",
                                   note="" if ok else (warn or f"expected 0x{c.expected_prod_id:04X}")))
        rng = info.gyro_range_dps
        ms.add(Measurement.verdict("gyro_range_dps", f"±{rng} °/s", PASS if rng == c.expected_range_dps else MARGINAL,
                                   label="gyro range (SENS_AVG)",
                                   note="" if rng == c.expected_range_dps else
                                   f"the procedure's limits assume ±{c.expected_range_dps} °/s"))
        ms.add(Measurement.info("firmware", info.firmware or "(none)", label="bridge firmware"))
        dropped = e.dropped - self.dropped0 if i_end is None else e.dropped_between(self.i_start, i_end - 1)
        rate = (n - 1 + dropped) / span
        nominal = float(info.nominal_rate_hz)
        ms.add(Measurement.info("nominal_rate_hz", nominal, "Hz", label="nominal rate", fmt=".1f"))
        ms.add(Measurement.info("rate_hz", rate, "Hz", label="measured rate", fmt=".2f"))
        ms.add(Measurement.judge("rate_error_ppm", (rate / nominal - 1.0) * 1e6, "ppm", lim.get("rate_error_ppm"),
                                 label="rate error", fmt=".0f"))
        crc = (getattr(e.link, "crc_errors", 0) if e.link is not None else 0) - self.crc0
        ms.add(Measurement.judge("crc_errors", int(crc), "", lim.get("crc_errors"), label="CRC errors"))
        ms.add(Measurement.judge("dropped_samples", int(dropped), "", lim.get("dropped_samples"),
                                 label="dropped samples"))
        bad = first_failure(ms)
        dev = info.to_dict()
        e.update_meta(connect={"measurements": [m.to_dict() for m in ms]})
        if bad is not None:
            self.finish_fail(f"{bad.label}: {bad.value_text()} (limit {bad.limit_text()})", device=dev)
        else:
            self.finish_ok(f"{adis.MODEL} on {e.source_label or 'the link'}: {rate:.1f} Hz, ±{rng} °/s", device=dev,
                           sample=i_end)

    def on_tick(self) -> None:
        if self.status != RUNNING:
            return
        e = self.e
        c = self.p.connect
        if e.wall() - self.t0_wall > c.timeout_s:
            if e.n == self.i_start:
                msg = (f"no data from {e.source_label or 'the sensor'} within {c.timeout_s:g} s: is the bridge "
                       "connected, powered and streaming?")
            elif e.info is None:
                msg = f"no INFO frame within {c.timeout_s:g} s: cannot check PROD_ID and the gyro range"
            else:
                msg = f"fewer than {c.measure_s:g} s of samples within {c.timeout_s:g} s"
            self.finish_fail(msg)


# --- 2. Identify ---------------------------------------------------------------------------------


class IdentifyStep(Step):
    key = "identify"
    kind = "identify"

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.existing: dict | None = None

    def begin(self) -> None:
        from ..profiles import serial_problem

        e = self.e
        self.attempt += 1
        self.ms.clear()
        self.open_event("identify", e.edge if e.auto and e.edge is not None else e.n)
        given = e.serial_given
        bridge = (e.info.serial if e.info is not None else "") or ""
        self.status = INPUT
        self.instruction = "Type or scan the unit's serial number, then press Enter."
        if given:
            note = f"the bridge reports {bridge}" if bridge and bridge != given else ""
            self._set(given, "command line", note)
            return
        refused = None
        if bridge:
            refused = serial_problem(bridge)
            if refused is None:
                self._set(bridge, "bridge")
                return
            shown = bridge if len(bridge) <= 40 else bridge[:40] + "…"
            self.message = (f"The bridge reports serial {shown!r}, refused: {refused}. "
                            f"Type or scan the unit's serial number.")
        else:
            self.message = "The bridge does not report a serial number."
        if self.e.auto:
            if refused:
                self.finish_fail(f"the bridge reports serial {bridge[:40]!r}, refused ({refused}); pass --serial S")
            else:
                self.finish_fail("no serial number: the bridge reports none; pass --serial S")

    def commands(self) -> list:
        return ["serial"] if self.status in (INPUT, DONE) else super().commands()

    def command(self, name: str, kw: dict) -> bool:
        if name == "serial" and self.status in (INPUT, DONE):
            value = str(kw.get("value") or "").strip()
            try:
                self._set(value, "operator")
            except BenchtoolError as err:
                self.message = str(err)
            return True
        return super().command(name, kw)

    def _set(self, serial: str, source: str, note: str = "") -> None:
        from ..profiles import history, load_profile, validate_serial

        e = self.e
        validate_serial(serial)
        was_done = self.status == DONE
        e.serial = serial
        e.update_meta(serial=serial, serial_source=source)
        e.event("input", action="serial", step="identify", serial=serial, source=source)
        self.ms.clear()
        self.ms.add(Measurement.verdict("serial", serial, MARGINAL if note else PASS, label=f"serial ({source})",
                                        note=note))
        self.existing = None
        try:
            prof = load_profile(e.profiles_dir, serial)
        except BenchtoolError:
            prof = None
        if prof is not None:
            g = prof.get("gyro", {})
            try:
                versions = len(history(e.profiles_dir, serial))
            except BenchtoolError:
                versions = 0
            self.existing = {"created": prof.get("created"), "method": prof.get("fit", {}).get("method"),
                             "temperature_c": prof.get("conditions", {}).get("temperature_c"),
                             "bias_dps": g.get("bias_dps"), "scale": g.get("scale"), "cross": g.get("cross"),
                             "residual_after_deg": prof.get("fit", {}).get("residual_after_deg"),
                             "versions": versions, "profile": prof}
            self.ms.add(Measurement.info("existing_profile", str(prof.get("created")), label="existing profile",
                                         note=f"{versions} version(s) on file; this session adds one"))
        else:
            self.ms.add(Measurement.info("existing_profile", "none", label="existing profile",
                                         note="the first calibration of this unit"))
        msg = f"Unit {serial}" + (f" ({note})" if note else "")
        if was_done:
            self.message = msg
            e.changed(force=True)
            return
        self.finish_ok(msg)


# --- 3. Warm-up ----------------------------------------------------------------------------------


class WarmupStep(Step):
    key = "warmup"
    kind = "warmup"
    overridable = True
    interruptible = False
    from_edge = True
    holds_hand = True
    BIN_S = 0.5
    LOOKAHEAD_S = 3.0

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.t_begin: float | None = None
        self.pts_t: list = []
        self.pts_T: list = []
        self._pk = None
        self._ps = 0.0
        self._pn = 0
        self.T0: float | None = None
        self.deadline_s = 0.0
        self.i_start: int | None = None

    def plot_window_s(self) -> float:
        return 30.0

    def begin(self) -> None:
        w = self.p.warmup
        self.attempt += 1
        self.status = RUNNING
        self.deadline_s = w.timeout_s
        self.instruction = (f"Let the sensor warm up to {w.target_temp_c:g} °C and settle; do not move it. "
                            "o: override (with a reason) to go on anyway.")
        self.message = "Waiting for temperature readings…"
        self.phase = "WARMING UP"

    def commands(self) -> list:
        c = super().commands()
        if self.status == RUNNING:
            c.append("override")
        return c

    def command(self, name: str, kw: dict) -> bool:
        if name == "redo" and self.status == FAILED:  # keep waiting
            self.e.event("input", action="wait", step=self.key)
            self.deadline_s += self.p.warmup.timeout_s
            self.status = RUNNING
            self.outcome = None
            self.message = f"Waiting {self.p.warmup.timeout_s:g} s more."
            return True
        if name == "override" and self.status in (RUNNING, FAILED):
            reason = str(kw.get("reason") or "").strip()
            if not reason:
                self.message = "An override needs a reason (it goes into the record)."
                return True
            self._close_points()
            self.override(reason)
            return True
        return super().command(name, kw)

    def override(self, reason: str) -> None:
        super().override(reason)
        self._record_step()

    def _close_points(self) -> None:
        pass

    def _record_step(self, i_end: int | None = None) -> None:
        if self.i_start is not None:
            self.e.warmup_step = an.step_dict("warmup", "warmup", self.i_start, self.e.n if i_end is None else i_end)

    def on_data(self, i0: int, i1: int) -> None:
        if self.status not in (RUNNING, FAILED):
            return
        e = self.e
        b = e.batch(i0, i1)
        t = (b.t_us - e.t_first_us) * 1e-6
        T = b.temp_c.astype(float)
        # (--auto, simulated hand) the sensor streams at most LOOKAHEAD_S past what the session has
        # judged: when the warm-up ends, the static step's hold (at its end) is still ahead of it
        rate = float(e.info.nominal_rate_hz) if e.info is not None else e.fs
        e.hand_hold(i1 + int(self.LOOKAHEAD_S * rate))
        if self.t_begin is None:
            self.t_begin = float(t[0])
            self.i_start = i0
            self.T0 = float(T[: min(len(T), 200)].mean())
            self.open_event("warmup", i0, attempt=self.attempt)
        keys = np.floor((t - self.t_begin) / self.BIN_S).astype(np.int64)
        # the partial bin carried over, then complete bins; judged as each bin completes, at the
        # bin's end (its last sample + 1): the step ends at a sample the data define, whatever
        # the batches
        starts = np.flatnonzero(np.diff(keys, prepend=keys[0] - 1))
        sums = np.add.reduceat(T, starts)
        cnts = np.diff(np.append(starts, len(T)))
        ks = keys[starts]
        for k, s, c, j in zip(ks.tolist(), sums.tolist(), cnts.tolist(), starts.tolist()):
            if self._pk is None or k == self._pk:
                self._pk = k
                self._ps += s
                self._pn += c
            else:
                self.pts_t.append(self.t_begin + (self._pk + 0.5) * self.BIN_S)
                self.pts_T.append(self._ps / self._pn)
                t_end = self.t_begin + (self._pk + 1) * self.BIN_S
                self._pk, self._ps, self._pn = k, s, c
                self._evaluate(t_end, i0 + j)
                if self.status not in (RUNNING, FAILED):
                    return

    def judging_window_s(self) -> float:
        """The window the slope is judged over: the procedure's, but at least long enough that
        one TEMP_OUT step (0.14 °C) inside it reads as a slope within the limit (a least-squares
        line through a single step of ``q`` in a window ``T`` has slope 1.5 q / T)."""
        w = self.p.warmup
        lim = w.limits.get("slope_c_per_min")
        hi = None
        if lim is not None:
            bounds = [abs(x) for x in (lim.low, lim.high) if x is not None]
            hi = min(bounds) if bounds else None
        need = 1.5 * adis.TEMP_C_PER_LSB / (hi / 60.0) if hi else 0.0
        return max(w.stability_window_s, need)

    def _band(self, T: float) -> bool:
        """In the target band, with hysteresis of half a TEMP_OUT step at either edge: a reading
        must be half a step inside the band to enter it and half a step outside to leave it."""
        lim = self.p.warmup.limits.get("temperature_c")
        if lim is None:
            return True
        h = 0.5 * adis.TEMP_C_PER_LSB
        sh = (lambda x, d: None if x is None else x + d)  # noqa: E731
        if self._in_band:
            wide = Limit(sh(lim.low, -h), sh(lim.high, h))
            self._in_band = wide.check(T) != FAIL
        else:
            narrow = Limit(sh(lim.low, h), sh(lim.high, -h))
            self._in_band = narrow.check(T) != FAIL
        return self._in_band

    _in_band = False

    def _fit(self, t_now: float, window: float):
        tt = np.asarray(self.pts_t)
        TT = np.asarray(self.pts_T)
        sel = tt >= t_now - window
        x, y = tt[sel] - t_now, TT[sel]
        if len(x) < 3:
            return None
        slope, icpt = np.polyfit(x, y, 1)
        return float(icpt), float(slope) * 60.0

    def _evaluate(self, t_now: float, i1: int) -> None:
        w = self.p.warmup
        lim = w.limits
        elapsed = t_now - self.t_begin
        tgt = w.target_temp_c
        if not self.pts_t:
            return
        T_last = self.pts_T[-1]
        span = tgt - self.T0
        self.progress = float(min(1.0, max(0.0, (T_last - self.T0) / span))) if abs(span) > 0.3 else 1.0
        self.countdown_s = None
        win = self.judging_window_s()
        if elapsed < win or len(self.pts_t) < 4:
            self.phase = "WARMING UP"
            self.message = (f"{T_last:.2f} °C, target {tgt:g} °C: warming; judging the slope over "
                            f"{win:.0f} s ({elapsed:.0f} s so far)")
            m = Measurement.judge("temperature_c", T_last, "°C", lim.get("temperature_c"), label="temperature",
                                  fmt=".2f")
            self.ms.add(self._warming(m))
            return
        T_now, slope = self._fit(t_now, win)
        in_band = self._band(T_now)
        m_T = Measurement.judge("temperature_c", T_now, "°C", lim.get("temperature_c"), label="temperature",
                                fmt=".2f")
        m_s = Measurement.judge("slope_c_per_min", slope, "°C/min", lim.get("slope_c_per_min"),
                                label=f"slope over {win:.0f} s", fmt=".3f")
        steady = m_s.outcome != FAIL
        if in_band and m_T.outcome == FAIL:  # inside the hysteresis: not a failure
            m_T = Measurement.verdict("temperature_c", m_T.value_text(), MARGINAL, label="temperature",
                                      note=f"within half a TEMP_OUT step ({adis.TEMP_C_PER_LSB:g} °C) of the band")
        if in_band and steady:
            self.ms.add(m_T)
            self.ms.add(m_s)
            self._record_step(i1)
            self.e.update_meta(warmup={"temperature_c": T_now, "slope_c_per_min": slope, "elapsed_s": elapsed,
                                       "judged_over_s": win})
            self.finish_ok(f"Stable at {T_now:.2f} °C ({slope:+.3f} °C/min over {win:.0f} s) after {elapsed:.0f} s. "
                           "Next: the static capture — do not touch the sensor.", sample=i1)
            return
        stall = self._stalled(t_now, T_now, tgt)
        if stall is not None:
            gap = T_now - tgt
            self.ms.add(Measurement.verdict("temperature_c", m_T.value_text(), MARGINAL, label="temperature",
                                            note=f"heater stalled {abs(gap):.2f} °C {'below' if gap < 0 else 'above'} "
                                                 f"the {tgt:g} °C target"))
            self.ms.add(m_s)
            self._record_step(i1)
            text = (f"The heater stalled at {T_now:.2f} °C, {abs(gap):.2f} °C {'short of' if gap < 0 else 'above'} "
                    f"the {tgt:g} °C target (no change over {stall:.0f} s): going on at {T_now:.2f} °C; "
                    "the profile records that temperature.")
            self.e.warn(f"Warm-up: {text}")
            self.e.update_meta(warmup={"temperature_c": T_now, "slope_c_per_min": slope, "elapsed_s": elapsed,
                                       "stalled": True, "off_target_c": gap})
            self.finish_ok(text, sample=i1)
            return
        if self.status == RUNNING and elapsed > self.deadline_s:
            self.ms.add(m_T)
            self.ms.add(m_s)
            self.finish_fail(f"not stable at {tgt:g} °C after {elapsed:.0f} s ({T_now:.2f} °C, "
                             f"{slope:+.2f} °C/min)" + self.keys(": o to override with a reason, r to wait longer"),
                             close=False)
            return
        if self.status == RUNNING:
            self.ms.add(self._warming(m_T))
            self.ms.add(self._warming(m_s, "WARMING" if not in_band else "SETTLING"))
            self.phase = "WARMING UP" if not in_band else "SETTLING"
            what = [f"{T_now:.2f} °C, target {tgt:g} °C"]
            if not steady:
                what.append(f"changing {slope:+.2f} °C/min")
            far = self._stall_far(t_now, T_now, tgt)
            if far:
                what.append(far)
            self.message = ("Warming: " if not in_band else "Settling: ") + ", ".join(what)

    @staticmethod
    def _warming(m: Measurement, text: str = "WARMING") -> Measurement:
        """A reading still on its way to the target: shown as WARMING (or SETTLING), not judged yet."""
        if m.outcome != FAIL:
            return m
        return Measurement(m.name, m.value, m.unit, m.limit, INFO, m.label, "", m.fmt, status_text=text)

    def _flat_over(self, t_now: float) -> float | None:
        """Seconds over which the temperature has not changed by more than one TEMP_OUT step
        (the procedure's stall window), or None."""
        sw = self.p.warmup.stall_window_s
        if not self.pts_t or t_now - self.t_begin < sw:
            return None
        f = self._fit(t_now, sw)
        if f is None:
            return None
        if abs(f[1] / 60.0 * sw) <= adis.TEMP_C_PER_LSB:
            return sw
        return None

    def _stalled(self, t_now: float, T_now: float, tgt: float) -> float | None:
        w = self.p.warmup
        flat = self._flat_over(t_now)
        if flat is None or abs(T_now - tgt) > w.stall_max_c:
            return None
        return flat

    def _stall_far(self, t_now: float, T_now: float, tgt: float) -> str:
        w = self.p.warmup
        if self._flat_over(t_now) is not None and abs(T_now - tgt) > w.stall_max_c:
            return (f"not warming: stalled {abs(T_now - tgt):.1f} °C from the target (going on needs it within "
                    f"{w.stall_max_c:g} °C): check the heater" + self.keys(", o: override"))
        return ""


# --- 4./5. still steps ---------------------------------------------------------------------------


class StillStep(Step):
    """A still capture of ``duration_s`` with motion detection: motion restarts it (after the
    sensor is still again); after ``max_restarts`` restarts it fails."""

    duration_key = ""
    max_restarts = 5
    overridable = True
    max_auto_redos = 1
    from_edge = True
    holds_hand = True

    def duration_s(self) -> float:
        raise NotImplementedError

    def begin(self) -> None:
        self.attempt += 1
        self.restarts = 0
        self._start()

    def _start(self) -> None:
        e = self.e
        self.ms.clear()
        self.status = RUNNING
        self.i_start: int | None = None
        self.t0_us = None
        self.waiting_still = False
        self._motion_reason = ""
        self.mon = StillMonitor(self.p.rest, e.fs, None)
        self.phase = "DO NOT TOUCH"
        self.countdown_s = self.duration_s()
        self.progress = 0.0

    def redo(self) -> None:
        self.close_open_event("redo", "redo")
        self.restarts = 0
        self._start()

    def plot_since_s(self) -> float | None:
        if self.t0_us is None:
            return None
        return max(self.e.rel_s(self.t0_us) - 1.0, self.e.sample_time_s - 30.0)

    def plot_window_s(self) -> float:
        return self.duration_s() + 1.0

    def on_data(self, i0: int, i1: int) -> None:
        if self.status != RUNNING:
            return
        e = self.e
        if self.waiting_still:
            self.mon.feed(e.batch(i0, i1), stop=False)
            need = self.p.rest.still_again_s
            run = self.mon.still_run_s
            self.progress = min(1.0, run / need)
            if run >= need:
                self.e.warn(f"{self.title}: still again for {run:.1f} s; restarting the capture "
                            f"({self.restarts}/{self.max_restarts_n()})", record=True)
                waited = self.mon
                self._start()
                self.mon.seed(waited)  # the resting reference: the still stretch just seen
                self.message = "Restarted after motion: still again. Do not touch the sensor."
            else:
                why = self.mon.last_reason if run == 0 else None
                self.message = (f"Motion detected ({self._motion_reason}). The capture restarts after "
                                f"{need:g} s still: still for {run:.1f} s" + (f" ({why})" if why else "") + ".")
            return
        if self.i_start is None:
            self.i_start = i0
            self.t0_us = e.t_us_at(i0)
            self.open_event(self.key, i0, attempt=self.attempt, restart=self.restarts)
            # (--auto, simulated hand) the sensor waits just past this step's end, for the step after
            # it to begin at a defined sample (a track: the hand starts there); from the nominal
            # rate, with room for the clocks' tolerance
            rate = float(e.info.nominal_rate_hz) if e.info is not None else e.fs
            e.hand_hold(i0 + int(math.ceil(self.duration_s() * rate * 1.01)) + 8)
        a = max(i0, self.i_start)
        b = e.batch(a, i1)
        t_end = self.t0_us + self.duration_s() * 1e6
        k = int(np.searchsorted(b.t_us, t_end))
        reason = self.mon.feed(b[:k])
        if reason is not None:
            self._motion(reason)
            return
        problem = self._live_check(b[:k])
        if problem is not None:
            self.close_open_event("redo", problem)
            self.finish_fail(problem + self.keys(" r: redo the step, o: override (with a reason)."), close=False)
            return
        self._live(b[:k])
        el = (min(e.t_last_us, t_end) - self.t0_us) * 1e-6
        self.countdown_s = max(0.0, self.duration_s() - el)
        self.progress = min(1.0, el / self.duration_s())
        if not self.message.startswith("Restarted"):
            self.message = ""
        if k < len(b):
            self._complete(a + k)

    def max_restarts_n(self) -> int:
        return self.max_restarts

    def _live_check(self, b) -> str | None:
        """A step's own live check on still data (a failure message, or None)."""
        return None

    def _live(self, b) -> None:
        """The still samples of this attempt as they arrive (a hook: the static step's live Allan)."""

    def _motion(self, reason: str) -> None:
        self.e.hand_release()  # the step waits for the sensor to be still again: let it stream
        self.restarts += 1
        msg = f"motion detected ({reason})"
        self.close_open_event("redo", msg)
        self.e.warn(f"{self.title}: {msg}; restarting")
        if self.restarts > self.max_restarts_n():
            self.finish_fail(f"{msg}: restarted {self.max_restarts_n()} times" + self.keys("; r to try again"), close=False)
            return
        self.waiting_still = True
        self._motion_reason = reason
        self.mon = StillMonitor(self.p.rest, self.e.fs, None)
        self.phase = "MOTION DETECTED"
        self.countdown_s = None
        self.progress = 0.0  # now: how long it has been still again (not the capture's share)
        self.message = (f"Motion detected ({reason}). The capture restarts after "
                        f"{self.p.rest.still_again_s:g} s still. Do not touch the sensor.")

    def _complete(self, i_end: int) -> None:
        raise NotImplementedError


class StaticStep(StillStep):
    key = "static"
    kind = "static"

    def duration_s(self) -> float:
        return self.p.static.duration_s

    def max_restarts_n(self) -> int:
        return self.p.static.max_restarts

    def _start(self) -> None:
        super()._start()
        from ..noise import LiveAllan

        self.live_allan = LiveAllan(1.0 / self.e.fs)  # the curve grows while it records (bounded memory)
        self._close_spill()
        # a static step longer than the engine holds (an overnight noise run): its statistics are
        # accumulated while it records (the gyro and temperature as the wire's integers in
        # unlinked temporary files beside the capture, field sums), and the engine releases its
        # head; the fit reads its last hold_s, as replay does. A shorter one runs as it always has.
        self.long = self.duration_s() > self.e.hold_s()
        self._acc = _StaticAccum(self.e) if self.long else None
        self._released_to = None

    def _close_spill(self) -> None:
        acc = getattr(self, "_acc", None)
        if acc is not None:
            acc.close()
            self._acc = None

    def _live(self, b) -> None:
        if not len(b):
            return
        self.live_allan.add(b.gyro_dps)
        if self._acc is not None:
            self._acc.add(b)
            i1 = int(b.index[-1]) + 1
            e = self.e
            upto = i1 - e.hold_n()
            step = max(1, int(min(60.0, e.hold_s()) * e.fs))  # release a minute (at most hold_s) at a time
            if upto - (self._released_to or self.i_start) >= step:
                e.release(self.i_start, upto)
                self._released_to = upto

    def live_allan_curve(self) -> dict | None:
        la = getattr(self, "live_allan", None)
        if la is None or la.samples < 64:
            return None
        last = getattr(self, "_allan_shown", None)
        if last is not None and last[0] is la and la.samples - last[1] < self.e.fs:
            return last[2]  # recomputed once per second of data: the UI thread stays free
        tau, dev = la.curve()
        out = {"tau_s": tau, "adev_dps": dev, "samples": la.samples, "block": la.block} if tau.size else None
        self._allan_shown = (la, la.samples, out)
        return out

    def begin(self) -> None:
        super().begin()
        self.instruction = (f"Do not touch the sensor or the bench for {self.duration_s():g} s: bias and noise. "
                            "Motion restarts the capture.")

    def _complete(self, i_end: int) -> None:
        if self._acc is not None:
            try:
                self._complete_streamed(i_end)
            finally:
                self._close_spill()
            return
        from ..fit.common import noise_density

        e = self.e
        b = e.batch(self.i_start, i_end)
        g = b.gyro_dps
        fs = e.fs
        lim = self.p.static.limits
        mean = g.mean(axis=0)
        sd = g.std(axis=0, ddof=1)
        # ARW judged from the white-noise density at tau = 0.1 s (many averages: precise on 30 s);
        # `benchtool noise` and the report fit the Allan deviation's -1/2 line at 1 s instead, a
        # wider estimate on a short capture: both are shown, with the report's interval, so a
        # difference between them says why
        arw = noise_density(g, fs) * 60.0
        arw_allan, arw_ci = _arw(g, fs)
        self._judge_gyro(mean, sd, arw, arw_allan, arw_ci, i_end)
        T = b.temp_c.astype(float)
        if "temperature_c" in lim:
            self.ms.add(Measurement.judge("temperature_min_c", float(T.min()), "°C", lim["temperature_c"],
                                          label="temperature min", fmt=".2f"))
            self.ms.add(Measurement.judge("temperature_max_c", float(T.max()), "°C", lim["temperature_c"],
                                          label="temperature max", fmt=".2f"))
        if "temp_slope_c_per_min" in lim:
            self.ms.add(Measurement.judge("temp_slope_c_per_min", _max_slope(b, self.p.rest.window_s * 60.0), "°C/min",
                                          lim["temp_slope_c_per_min"], label="temperature slope (worst)",
                                          fmt=".3f"))
        e.static_field = (b.mag_gauss.mean(axis=0), b.accel_g.mean(axis=0))
        self.stats = {"mean_dps": mean.tolist(), "sigma_dps": sd.tolist(), "arw_deg_per_sqrt_hr": arw.tolist(),
                      "arw_method": "white-noise density at tau 0.1 s", "arw_allan_deg_per_sqrt_hr": arw_allan.tolist(),
                      "arw_allan_ci_deg_per_sqrt_hr": [list(x) for x in arw_ci],
                      "duration_s": float((b.t_us[-1] - b.t_us[0]) * 1e-6), "temp_c": float(T.mean())}
        bad = first_failure(self.ms)
        if bad is not None:
            self.finish_fail(f"{bad.label}: {bad.value_text()} (limit {bad.limit_text()})", sample=i_end)
            return
        e.static_step = an.step_dict("static", "static", self.i_start, i_end)
        e.static_fit_step = e.static_step
        e.static_mean_dps = mean
        e.update_meta(static=self.stats)
        dur = (b.t_us[-1] - b.t_us[0]) * 1e-6
        self.finish_ok(f"Bias {', '.join(f'{x:+.3f}' for x in mean)} °/s; ARW "
                       f"{', '.join(f'{x:.2f}' for x in arw)} °/√h (τ 0.1 s; datasheet 2.0); the report's Allan "
                       f"fit of these {dur:.0f} s: {', '.join(f'{x:.2f}' for x in arw_allan)} "
                       f"±{_arw_pm(arw_allan, arw_ci):.0f} %", sample=i_end)

    def _judge_gyro(self, mean, sd, arw, arw_allan, arw_ci, i_end: int) -> None:
        """The static step's gyro measurements (mean, σ, ARW with the report's Allan figure) and its
        dropped samples, judged against the procedure's limits: one place for the in-memory and the
        streamed completion."""
        e = self.e
        lim = self.p.static.limits
        for i, a in enumerate("xyz"):
            self.ms.add(Measurement.judge(f"gyro_mean_dps_{a}", float(mean[i]), "°/s", lim.get("gyro_mean_dps"),
                                          label=f"mean rate {a}", fmt=".4f"))
        for i, a in enumerate("xyz"):
            self.ms.add(Measurement.judge(f"gyro_sigma_dps_{a}", float(sd[i]), "°/s", lim.get("gyro_sigma_dps"),
                                          label=f"noise σ {a}", fmt=".3f"))
        for i, a in enumerate("xyz"):
            lo, hi = arw_ci[i]
            self.ms.add(Measurement.judge(f"arw_deg_per_sqrt_hr_{a}", float(arw[i]), "°/√h",
                                          lim.get("arw_deg_per_sqrt_hr"), label=f"ARW {a} (datasheet 2.0)",
                                          fmt=".2f", note=f"τ 0.1 s; the report's Allan fit {arw_allan[i]:.2f} "
                                                          f"({lo:.2f}..{hi:.2f}, 68 %)"))
        self.ms.add(Measurement.judge("dropped_samples", e.dropped_between(self.i_start, i_end), "",
                                      self.p.tracks.limits.get("dropped_samples", Limit(high=0)),
                                      label="dropped samples", note="the link lost frames"))

    def _complete_streamed(self, i_end: int) -> None:
        """:meth:`_complete` of a long static step, from the statistics accumulated while it
        recorded (the same figures, in bounded memory); the fit and the track checks read its last
        ``hold_s`` (the engine keeps those samples), as replay does."""
        e = self.e
        acc = self._acc
        acc.close_writes()
        n = acc.sp.n
        if n != i_end - self.i_start:
            raise BenchtoolError(f"internal error: the static step accumulated {n} samples, not "
                                 f"{i_end - self.i_start}")
        fs = e.fs
        lim = self.p.static.limits
        mean, sd, arw, arw_allan, arw_ci = acc.gyro_figures(fs)
        self._judge_gyro(mean, sd, arw, arw_allan, arw_ci, i_end)
        t_min, t_max, t_mean, tb, Tb = acc.temperature()
        if "temperature_c" in lim:
            self.ms.add(Measurement.judge("temperature_min_c", t_min, "°C", lim["temperature_c"],
                                          label="temperature min", fmt=".2f"))
            self.ms.add(Measurement.judge("temperature_max_c", t_max, "°C", lim["temperature_c"],
                                          label="temperature max", fmt=".2f"))
        if "temp_slope_c_per_min" in lim:
            self.ms.add(Measurement.judge("temp_slope_c_per_min", _max_slope_bins(tb, Tb, self.p.rest.window_s * 60.0),
                                          "°C/min", lim["temp_slope_c_per_min"], label="temperature slope (worst)",
                                          fmt=".3f"))
        e.static_field = (acc.mag_sum / n, acc.accel_sum / n)
        dur = (acc.t_last_us - acc.t_first_us) * 1e-6
        hold = e.hold_s()
        fit_note = (f"the fit reads its last {hold:.0f} s (nearest the tracks), as replay does"
                    if e.step("fit") is not None else "")
        self.stats = {"mean_dps": mean.tolist(), "sigma_dps": sd.tolist(), "arw_deg_per_sqrt_hr": arw.tolist(),
                      "arw_method": "white-noise density at tau 0.1 s", "arw_allan_deg_per_sqrt_hr": arw_allan.tolist(),
                      "arw_allan_ci_deg_per_sqrt_hr": [list(x) for x in arw_ci],
                      "duration_s": float(dur), "temp_c": float(t_mean), "streamed": True}
        if fit_note:
            self.stats["fit_reads_last_s"] = hold
            self.ms.add(Measurement.info("fit_reads_last_s", hold, "s", label="the fit reads the last", fmt=".0f",
                                         note=f"of {dur:.0f} s: {fit_note}"))
        bad = first_failure(self.ms)
        if bad is not None:
            self.finish_fail(f"{bad.label}: {bad.value_text()} (limit {bad.limit_text()})", sample=i_end)
            return
        keep_from = max(self.i_start, i_end - e.hold_n())
        e.release(self.i_start, keep_from)
        e.static_step = an.step_dict("static", "static", self.i_start, i_end)
        e.static_fit_step = an.step_dict("static", "static", keep_from, i_end)
        e.static_mean_dps = mean
        e.update_meta(static=self.stats)
        self.finish_ok(f"Bias {', '.join(f'{x:+.3f}' for x in mean)} °/s; ARW "
                       f"{', '.join(f'{x:.2f}' for x in arw)} °/√h (τ 0.1 s; datasheet 2.0); the report's Allan "
                       f"fit of these {dur:.0f} s: {', '.join(f'{x:.2f}' for x in arw_allan)} "
                       f"±{_arw_pm(arw_allan, arw_ci):.0f} %" + (f"; {fit_note}" if fit_note else ""), sample=i_end)

    def override(self, reason: str) -> None:
        if self.i_start is not None and getattr(self, "stats", None):
            e = self.e
            e.static_step = an.step_dict("static", "static", self.i_start, e.n)
            held = max([b for a, b in e.released if a <= self.i_start < b] or [self.i_start])
            e.static_fit_step = an.step_dict("static", "static", held, e.n)
            e.static_mean_dps = np.asarray(self.stats["mean_dps"])
        super().override(reason)


class _StaticAccum:
    """A long static step's statistics as it records: the gyro and temperature as the wire's
    integers in a :class:`benchtool.noise.Spill` (unlinked temporary files beside the capture;
    read back in chunks for the Allan deviation), the magnetometer and accelerometer sums, the
    first and last timestamps."""

    def __init__(self, e) -> None:
        from ..noise import Spill

        cap = getattr(e, "capture", None)
        where = getattr(cap, "path", None)
        self.sp = Spill(str(where) if where is not None and os.path.isdir(str(where)) else None)
        self.mag_sum = np.zeros(3)
        self.accel_sum = np.zeros(3)
        self.t_first_us = None
        self.t_last_us = None

    def add(self, b) -> None:
        self.sp.add(b)
        self.mag_sum += b.mag_gauss.sum(axis=0)
        self.accel_sum += b.accel_g.sum(axis=0)
        if self.t_first_us is None:
            self.t_first_us = int(b.t_us[0])
        self.t_last_us = int(b.t_us[-1])

    def close_writes(self) -> None:
        self.sp.flush()

    def gyro_figures(self, fs: float):
        """(mean °/s, sigma °/s, ARW at τ 0.1 s °/√h, the Allan fit's ARW °/√h, its 68 % intervals)
        per axis, as :meth:`StaticStep._complete` computes them in memory."""
        from .. import noise
        from ..noise import _spill_block_means

        sp = self.sp
        n = sp.n
        scale = sp.gyro_dps_per_lsb
        mean, sd, arw, out, ci = [], [], [], [], []
        B = max(2, int(round(0.1 * fs)))
        for i, k in enumerate(("gx", "gy", "gz")):
            m = _spill_block_means(sp, k, 0, n, B)
            arw.append(math.sqrt(0.5 * float(np.mean(np.diff(m) ** 2)) * B / fs) * scale * 60.0)
            try:
                an_ = noise.axis_noise_streamed(sp, k, 0, n, 1.0 / fs, scale)
                out.append(60.0 * an_.white.coef)
                ci.append((60.0 * an_.white.lo, 60.0 * an_.white.hi))
                mean.append(an_.mean)
                sd.append(an_.sigma)
            except (BenchtoolError, ValueError, FloatingPointError):
                out.append(arw[-1])
                ci.append((arw[-1], arw[-1]))
                s1 = s2 = 0
                for _, y in sp.iter_chunks(k, 0, n):
                    y = y.astype(np.int64)
                    s1 += int(y.sum())
                    s2 += int((y * y).sum())
                mean.append(s1 / n * scale)
                sd.append(math.sqrt(max(n * s2 - s1 * s1, 0) / (n * (n - 1))) * scale)
        return np.asarray(mean), np.asarray(sd), np.asarray(arw), np.asarray(out), ci

    def temperature(self):
        """(min °C, max °C, mean °C, 1 s bin centres s, bin means °C) of the step."""
        sp = self.sp
        n = sp.n
        lo, hi, s1 = None, None, 0
        sums, cnts = np.zeros(0), np.zeros(0, np.int64)
        t0 = 0
        for a, y in sp.iter_chunks("temp", 0, n):
            y = y.astype(np.int64)
            lo = int(y.min()) if lo is None else min(lo, int(y.min()))
            hi = int(y.max()) if hi is None else max(hi, int(y.max()))
            s1 += int(y.sum())
            dt = sp.read("dt", a, a + len(y)).astype(np.int64)
            if a == 0:
                dt[0] = 0
            t = np.cumsum(dt) + t0
            t0 = int(t[-1])
            k = np.floor(t * 1e-6).astype(np.int64)
            nb = int(k[-1]) + 1
            T = adis.TEMP_C_AT_ZERO + y * adis.TEMP_C_PER_LSB
            if nb > sums.shape[0]:  # the times only grow: at most one new bin per second of data
                sums = np.concatenate([sums, np.zeros(nb - sums.shape[0])])
                cnts = np.concatenate([cnts, np.zeros(nb - cnts.shape[0], np.int64)])
            k = np.clip(k, 0, None)
            sums[:nb] += np.bincount(k, weights=T, minlength=nb)[:nb]
            cnts[:nb] += np.bincount(k, minlength=nb)[:nb]
        ok = cnts > 0
        tb = np.arange(sums.shape[0])[ok] + 0.5
        Tb = sums[ok] / cnts[ok]
        conv = (lambda v: adis.TEMP_C_AT_ZERO + v * adis.TEMP_C_PER_LSB)  # noqa: E731
        return float(conv(lo)), float(conv(hi)), float(conv(s1 / n)), tb, Tb

    def close(self) -> None:
        self.sp.close()


def _arw(g: np.ndarray, fs: float):
    """ARW (°/√h) per axis and its 68 % interval, from the Allan deviation's -1/2 slope (the same
    figures as :mod:`benchtool.noise`); the white-noise density at 0.1 s if that cannot run."""
    from .. import noise
    from ..fit.common import noise_density

    out, ci = [], []
    for i in range(3):
        try:
            w = noise.axis_noise(g[:, i], 1.0 / fs).white
            out.append(60.0 * w.coef)
            ci.append((60.0 * w.lo, 60.0 * w.hi))
        except (BenchtoolError, ValueError, FloatingPointError):
            v = float(noise_density(g[:, i:i + 1], fs)[0] * 60.0)
            out.append(v)
            ci.append((v, v))
    return np.asarray(out), ci


def _arw_pm(arw, ci) -> float:
    return 100.0 * max((hi - lo) / 2.0 / max(a, 1e-12) for a, (lo, hi) in zip(arw, ci))


def _max_slope(b, window_s: float) -> float:
    """Largest |slope| (°C/min) of the temperature over consecutive windows of ``window_s``
    (1 s bins, least squares per window)."""
    t = (b.t_us - b.t_us[0]) * 1e-6
    T = b.temp_c.astype(float)
    k = np.floor(t).astype(np.int64)
    nb = int(k[-1]) + 1
    cnt = np.bincount(k, minlength=nb)
    ok = cnt > 0
    Tb = np.bincount(k, weights=T, minlength=nb)[ok] / cnt[ok]
    tb = np.arange(nb)[ok] + 0.5
    return _max_slope_bins(tb, Tb, window_s)


def _max_slope_bins(tb: np.ndarray, Tb: np.ndarray, window_s: float) -> float:
    """:func:`_max_slope` of 1 s temperature bins (centres ``tb`` s, means ``Tb`` °C)."""
    W = max(3, int(round(window_s)))
    if len(tb) < W:
        W = len(tb)
    if W < 3:
        return 0.0
    worst_ = 0.0
    for i in range(0, len(tb) - W + 1, max(1, W // 2)):
        x, y = tb[i:i + W], Tb[i:i + W]
        worst_ = max(worst_, abs(float(np.polyfit(x - x.mean(), y, 1)[0])) * 60.0)
    return worst_


class AttitudeStep(StillStep):
    key = "attitude"
    kind = "attitude"

    def duration_s(self) -> float:
        return self.p.attitude.duration_s

    def max_restarts_n(self) -> int:
        return self.p.static.max_restarts

    def begin(self) -> None:
        super().begin()
        self.instruction = "Keep the sensor still: gravity and the magnetic field give the start attitude."

    def _field_limit(self) -> Limit:
        return self.p.attitude.limits.get("field_change_rel") or Limit(high=0.02, marginal_high=0.01)

    def _reference_field(self, b):
        """The static capture's field when the sensor is still in the static capture's pose (its
        gravity agrees), else the field at this step's first window (a restart after motion may
        have left it in another pose)."""
        ref = getattr(self.e, "static_field", None)
        acc = b.accel_g.mean(axis=0)
        if ref is not None and float(np.abs(acc - ref[1]).max()) <= 0.01:
            return ref[0], "the static capture"
        if getattr(self, "_own_ref", None) is None:
            self._own_ref = b.mag_gauss.mean(axis=0)
        return self._own_ref, "the step's start"

    def _start(self) -> None:
        super()._start()
        self._own_ref = None

    def _live_check(self, b) -> str | None:
        if len(b) < 8:
            return None
        ref, where = self._reference_field(b)
        m = b.mag_gauss.mean(axis=0)
        n0 = float(np.linalg.norm(ref))
        if not n0 > 0.05:  # no magnetometer (or no field): nothing to compare
            return None
        d = float(np.linalg.norm(m - ref))
        rel = d / n0
        lim = self._field_limit()
        self.ms.add(Measurement.judge("field_change_rel", rel, "", lim, label=f"field change since {where}",
                                      fmt=".3f", note="magnetic disturbance"))
        if lim.check(rel) == FAIL:
            self.phase = "MAGNETIC DISTURBANCE"
            return (f"Magnetic disturbance: the field changed by {rel * 100:.0f} % ({d * 1000:.0f} mgauss) since "
                    f"{where}, the sensor still: a magnet or iron near the bench? Move it away.")
        return None

    def _complete(self, i_end: int) -> None:
        e = self.e
        b = e.batch(self.i_start, i_end)
        lim = self.p.attitude.limits
        a = b.accel_g
        m = b.mag_gauss
        n = len(b)
        am, mm = a.mean(axis=0), m.mean(axis=0)
        sa = float(a.std(axis=0, ddof=1).mean() / math.sqrt(n))
        sm = float(m.std(axis=0, ddof=1).mean() / math.sqrt(n))
        ra = att.rest_attitude(am, mm, sa, sm)
        R = ra.R
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, R[2, 2]))))
        heading = math.degrees(math.atan2(-R[1, 0], R[0, 0])) % 360.0
        self.ms.add(Measurement.info("gravity_g", am.tolist(), "g", label="gravity vector", fmt=".3f"))
        self.ms.add(Measurement.info("field_gauss", mm.tolist(), "gauss", label="magnetic vector", fmt=".3f"))
        self.ms.add(Measurement.judge("g_norm_g", ra.g_norm_g, "g", lim.get("g_norm_g"), label="|g|", fmt=".4f"))
        self.ms.add(Measurement.judge("b_norm_gauss", ra.b_norm_gauss, "gauss", lim.get("b_norm_gauss"), label="|B|",
                                      fmt=".4f"))
        self.ms.add(Measurement.judge("dip_deg", ra.dip_deg, "°", lim.get("dip_deg"), label="dip", fmt=".2f"))
        self.ms.add(Measurement.info("tilt_deg", tilt, "°", label="tilt (z from up)", fmt=".1f"))
        self.ms.add(Measurement.info("heading_deg", heading, "°", label="heading (x from north)", fmt=".1f"))
        info = {"g_norm_g": ra.g_norm_g, "b_norm_gauss": ra.b_norm_gauss, "dip_deg": ra.dip_deg,
                "gravity_g": am.tolist(), "field_gauss": mm.tolist(), "tilt_deg": tilt, "heading_deg": heading}
        self._result = (info, an.step_dict("attitude", "attitude", self.i_start, i_end))
        bad = first_failure(self.ms)
        if bad is not None:
            self.finish_fail(f"{bad.label}: {bad.value_text()} (limit {bad.limit_text()})", sample=i_end)
            return
        e.initial_attitude = info
        e.attitude_step = an.step_dict("attitude", "attitude", self.i_start, i_end)
        e.update_meta(attitude=info)
        self.finish_ok(f"|g| {ra.g_norm_g:.3f} g, |B| {ra.b_norm_gauss:.3f} gauss, dip {ra.dip_deg:.1f}°",
                       sample=i_end)

    def override(self, reason: str) -> None:
        res = getattr(self, "_result", None)
        if res is not None:
            self.e.initial_attitude, self.e.attitude_step = res
        super().override(reason)


# --- 6. Tracks -----------------------------------------------------------------------------------


class TracksStep(Step):
    holds_hand = True
    key = "tracks"
    kind = "track"

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.k = 0
        self.extra_used = 0
        self.reports: list = []
        self.advice: dict | None = None
        self.win: dict | None = None
        self.peak = 0.0
        self.want_extra = False
        self.total_attempts = 0
        self._mag_pending = None

    @property
    def count(self) -> int:
        return self.p.tracks.count

    def extra_left(self) -> int:
        return max(0, self.p.tracks.extra_max - self.extra_used)

    def n_accepted(self) -> int:
        return len(self.e.accepted_tracks)

    def details(self) -> dict:
        # the attempt on screen: the one under way or just judged; while ready, the one to come
        shown = self.attempt + 1 if self.status in (READY, PENDING) else max(1, self.attempt)
        d = {"k": self.k, "count": self.count, "attempt": shown, "accepted": self.n_accepted(),
             "extra": self.k > self.count, "extra_left": self.extra_left(), "phase": self.phase,
             "total": max(self.count, self.k)}
        return {"track": d if self.status != PENDING else None, "track_reports": tuple(self.reports),
                "advice": self.advice, "peak_dps": self.peak}

    def plot_since_s(self) -> float | None:
        w = self.win
        if self.status == RUNNING and w is not None and w.get("t0_us") is not None:
            return self.e.rel_s(w["t0_us"]) - 0.5
        return None

    def plot_window_s(self) -> float:
        return self.p.tracks.duration_s + 1.0

    # --- transitions
    def begin(self) -> None:
        if self.k == 0:
            self.k = 1
        elif self.want_extra:
            self.want_extra = False
            self.extra_used += 1
            self.k += 1
        self.attempt = 0
        self._ready()

    def _ready(self) -> None:
        tp = self.p.tracks
        self.status = READY
        self.phase = "READY"
        self.countdown_s = None
        self.progress = None
        self.ms.clear()
        motion = tp.duration_s - 2 * tp.rest_s
        label = f"Track {self.k} of {self.count}" if self.k <= self.count else f"Extra track {self.k - self.count}"
        start = "" if self.e.auto else " Space: start."
        self.instruction = (f"{label}: hold still {tp.rest_s:g} s, move for {motion:g} s (large turns about "
                            f"all axes, under ±{self.e.gyro_range_dps:g} °/s), hold still {tp.rest_s:g} s.{start}")
        self.message = ""
        if self.e.auto:
            self.e.later(self.start_attempt)

    def commands(self) -> list:
        s = self.status
        if s == READY:
            return ["start"]
        if s == DONE:
            c = []
            if self.n_accepted() < self.count:
                c += ["start", "next"]
            elif self.extra_left():
                c.append("extra")
            return c
        if s == FAILED:
            return (["keep"] if self._mag_pending else []) + ["redo", "fail"]
        if s == INTERRUPTED:
            return ["redo"]
        return []

    def bar_status(self) -> str:
        """The steps bar: the tracks are done only when enough are accepted."""
        if self.status == DONE and self.n_accepted() < self.count:
            return RUNNING
        return self.status

    def can_next(self) -> bool:
        return self.status == DONE and self.n_accepted() >= self.count

    def command(self, name: str, kw: dict) -> bool:
        e = self.e
        if name == "start" and self.status == READY:
            e.event("input", action="start", step=f"track{self.k}")
            self.start_attempt()
            return True
        if name in ("next", "start") and self.status == DONE and self.n_accepted() < self.count:
            e.event("input", action=name, step=f"track{self.k}")
            self.k += 1
            self.attempt = 0
            self._ready()
            if name == "start":
                self.start_attempt()
            return True
        if name == "keep" and self.status == FAILED and self._mag_pending:
            self._keep()
            return True
        if name == "redo" and self.status in (FAILED, INTERRUPTED):
            e.event("input", action="redo", step=f"track{self.k}")
            self._mag_pending = None
            self.close_open_event("redo", "redo")
            self._ready()
            return True
        if name == "extra" and self.status == DONE and self.n_accepted() >= self.count and self.extra_left():
            e.event("input", action="extra", step=f"track{self.k + 1}")
            self.extra_used += 1
            self.k += 1
            self.attempt = 0
            self._ready()
            return True
        return super().command(name, kw)

    def redo(self) -> None:
        self._mag_pending = None
        self.close_open_event("redo", "redo")
        self._ready()

    def auto_failed(self, message: str) -> bool:
        if self.attempt < self.p.tracks.max_attempts:
            self.e.warn(f"track {self.k} rejected ({message}); redoing it ({self.attempt}/{self.p.tracks.max_attempts})",
                        record=False)
            self.close_open_event("redo", "redone (--auto)")
            self._ready()
            return True
        return False

    def interrupt(self, reason: str) -> None:
        if self.status == RUNNING:
            self.close_open_event("redo", reason)
            self.status = INTERRUPTED
            self.phase = ""
            self.countdown_s = None
            self.message = f"Track {self.k} interrupted: {reason}. It will be redone."

    def start_attempt(self) -> None:
        e = self.e
        tp = self.p.tracks
        if self.status != READY:
            return
        self.attempt += 1
        self.total_attempts += 1
        self._mag_pending = None
        self.peak = 0.0
        self.ms.clear()
        name = f"track{self.k}"
        motion_s = tp.duration_s - 2 * tp.rest_s
        w = {"name": name, "t0_us": None, "motion_at_us": None, "hand": None}
        if e.hand is not None:
            rec = e.hand.perform(rest_s=tp.rest_s, motion_s=motion_s)
            s = e.sensor_to_index(rec["start"])
            if s is not None:
                w.update(mode="index", start=max(s, e.n), hand=rec["kind"], motion_start=e.sensor_to_index(rec["motion_start"]),
                         motion_end=e.sensor_to_index(rec["motion_end"]), end=e.sensor_to_index(rec["end"]))
            else:
                w.update(mode="time", start=e.n, hand=rec["kind"])
        else:
            w.update(mode="time", start=e.n, wait_motion=e.auto)
            if e.auto:
                ref = e.static_mean_dps if e.static_mean_dps is not None else None
                w["mon"] = StillMonitor(self.p.rest, e.fs, ref)
        self.win = w
        self.status = RUNNING
        self.phase = "HOLD STILL"
        self.countdown_s = tp.duration_s
        self.progress = 0.0
        self.message = ""
        extra = {"hand": w["hand"]} if w["hand"] else {}
        self.open_event(name, w["start"], attempt=self.attempt, track=self.k, **extra)

    def on_data(self, i0: int, i1: int) -> None:
        if self.status != RUNNING:
            return
        e = self.e
        w = self.win
        tp = self.p.tracks
        a = max(i0, w["start"])
        if a >= i1:
            self.phase = "HOLD STILL"
            return
        b = e.batch(a, i1)
        if w["t0_us"] is None:
            w["t0_us"] = int(b.t_us[0])
        g = np.abs(b.gyro_dps)
        if len(g):
            self.peak = max(self.peak, float(g.max()))
            # saturation: rejected at once (the rest of the motion cannot save the track)
            rng = float(e.gyro_range_dps)
            sat = Limit(high=rng * (1 - tp.saturation_margin), marginal_high=rng * (1 - tp.saturation_marginal))
            gmax = g.max(axis=1)
            over = np.flatnonzero(gmax > sat.high)
            if over.size and (w["mode"] != "index" or a + int(over[0]) < w["end"]):
                j = int(np.argmax(gmax))
                self._saturated(a + int(over[0]), a + j, float(gmax[j]), sat)
                return
        fs = e.fs
        if w["mode"] == "index":
            pos = (e.n - w["start"]) / fs
            t_rel = pos
            end_rel = (w["end"] - w["start"]) / fs
            if e.n >= w["end"]:
                self._evaluate(w["end"])
                return
        else:
            t_rel = (e.t_last_us - w["t0_us"]) * 1e-6
            end_rel = tp.duration_s
            if w.get("wait_motion"):
                if w["motion_at_us"] is None:
                    after = b[int(np.searchsorted(b.t_us, w["t0_us"] + tp.rest_s * 1e6)):]
                    if len(after) and w["mon"].feed(after) is not None:
                        w["motion_at_us"] = int(after.t_us[-1])
                    elif t_rel > tp.rest_s + tp.motion_timeout_s:
                        self.finish_fail(f"no motion within {tp.motion_timeout_s:g} s: move the sensor when told "
                                         "(track timed out)")
                        return
                if w["motion_at_us"] is None:
                    self.phase = "MOVE NOW" if t_rel >= tp.rest_s else "HOLD STILL"
                    self.countdown_s = None
                    self.message = "Waiting for motion…" if t_rel >= tp.rest_s else ""
                    return
                end_rel = (w["motion_at_us"] - w["t0_us"]) * 1e-6 + tp.duration_s - tp.rest_s
            if t_rel >= end_rel:
                end_idx = e.index_at_time(w["t0_us"] + end_rel * 1e6, w["start"])
                self._evaluate(end_idx)
                return
        self.countdown_s = max(0.0, end_rel - t_rel)
        self.progress = min(1.0, t_rel / end_rel) if end_rel > 0 else 1.0
        if t_rel < tp.rest_s:
            self._phase("HOLD STILL", "hold the sensor still in its start position.")
        elif t_rel < end_rel - tp.rest_s:
            self._phase("MOVE NOW", f"turn the sensor by large angles about all three axes, below "
                                    f"±{e.gyro_range_dps:g} °/s.")
        else:
            self._phase("HOLD STILL", "hold it still in its new position until the countdown ends.")

    def _saturated(self, i_over: int, i_peak: int, peak: float, sat: Limit) -> None:
        """Reject the attempt now: the rate went beyond the range's margin at sample ``i_over``
        (the peak seen so far: ``i_peak``)."""
        e = self.e
        w = self.win
        rng = float(e.gyro_range_dps)
        self.ms.add(Measurement.judge("peak_rate_dps", peak, "°/s", sat, label="peak rate", fmt=".1f",
                                      note=f"saturation: the gyro reaches its ±{rng:g} °/s range"))
        t_over = e.t_us_at(i_over)
        late_s = (e.t_last_us - t_over) * 1e-6 if t_over is not None and e.t_last_us is not None else 0.0
        fields = {"peak_dps": peak, "peak_sample": int(i_peak), "over_sample": int(i_over), "track": self.k,
                  "attempt": self.attempt, "rejected_after_s": round(late_s, 4)}
        if w.get("hand"):
            fields["hand"] = w["hand"]
        self.progress = None
        self.countdown_s = None
        self._reject(an.saturation_reason(peak, rng, sat.describe("°/s")), e.n, float("nan"), peak, fields)

    def _phase(self, phase: str, what: str) -> None:
        if phase != self.phase or not self.instruction.endswith(what):
            self.phase = phase
            label = f"Track {self.k} of {self.count}" if self.k <= self.count else f"Extra track {self.k - self.count}"
            self.instruction = f"{label}, {phase.lower()}: {what}"

    def _evaluate(self, end_idx: int) -> None:
        e = self.e
        w = self.win
        name = w["name"]
        st = e.fit_static()
        track = an.step_dict(name, "track", w["start"], end_idx)
        self.phase = "CHECKING"
        if st is None:
            chk = an.TrackCheck(False, "no static capture to compare with", [], float("nan"), self.peak)
        else:
            b = e.batch(st["start"], end_idx)
            chk = an.check_track(b, st["start"], st, track, procedure=self.p, gyro_range_dps=e.gyro_range_dps,
                                 initial=e.initial_attitude, dropped=e.dropped_between(w["start"], end_idx))
        for m in chk.measurements:
            self.ms.add(m)
        self.progress = 1.0
        self.countdown_s = 0.0
        fields = {"rotation_deg": chk.rotation_deg, "peak_dps": chk.peak_dps, "track": self.k,
                  "attempt": self.attempt}
        if w.get("hand"):
            fields["hand"] = w["hand"]
        if chk.notes:
            fields["notes"] = list(chk.notes)
        if not chk.accepted:
            self._reject(chk.reason, end_idx, chk.rotation_deg, chk.peak_dps, fields)
            return
        magnetic, cost = self._magnetic(track, chk)
        if magnetic is None:
            self._accept(track, chk, end_idx, fields)
            return
        fields.update(magnetic=magnetic, cost=cost)
        if e.auto:  # nobody to move the magnet away: keep the track as gravity-only, say what it costs
            e.warn(f"track {self.k}: magnetic disturbance ({magnetic}); kept gravity-only: {cost}")
            self._accept(track, chk, end_idx, dict(fields, gravity_only=True), note=" Kept gravity-only.")
            return
        self._mag_pending = (track, chk, end_idx, dict(fields))
        self.reports.append({"name": name, "track": self.k, "attempt": self.attempt, "accepted": False,
                             "reason": f"magnetic disturbance: {magnetic}", "rotation_deg": chk.rotation_deg,
                             "peak_dps": chk.peak_dps, "hand": w.get("hand")})
        self.phase = "MAGNETIC DISTURBANCE"
        self.instruction = ("A magnet or iron near the bench? The field at this track's rests changed. "
                            "k: keep it gravity-only, r: redo it (move the magnet away first).")
        self.finish_fail(f"Track {self.k}: magnetic disturbance ({magnetic}). Gravity-only costs {cost}.",
                         sample=end_idx, **fields)
        self.phase = "MAGNETIC DISTURBANCE"

    def _magnetic(self, track: dict, chk) -> tuple[str | None, str]:
        """A magnetic disturbance at the track's rests, and what keeping it gravity-only costs.
        Judged as the fit will: with the static capture, the attitude and every accepted track
        (the magnetometer self-calibrates on them). A single track's rests cannot be told from the
        magnetometer's own hard and soft iron (the field's magnitude changes with the attitude by
        as much), so track 1 alone counts only beyond the procedure's b_change_rel/dip limits."""
        e = self.e
        if chk.magnetic:
            why = chk.magnetic
        else:
            why = None
        fd = None
        try:
            st = e.fit_static()
            steps = [st] + ([e.attitude_step] if e.attitude_step else []) + list(e.accepted_tracks) + [track]
            last = max(int(s["end"]) for s in steps)
            _, fd = an.fit_data(e.batch(st["start"], last), steps, self.p.warmup.target_temp_c, st["start"])
            td = next(t for t in fd.tracks if t.name == track["step"])
            flag = next((f for f in td.flags if f.startswith("magnetic disturbance")), None)
            if why is None and td.gravity_only and flag and self.n_accepted() >= 1:
                why = flag.removeprefix("magnetic disturbance (").removesuffix("): gravity only")
        except Exception:  # noqa: BLE001  (the track's own check has spoken; this is a refinement)
            fd = None
        if why is None:
            return None, ""
        cost = an.magnetic_cost(fd, track["step"]) if fd is not None else \
            "2 equations instead of 3 (its turn about the vertical is not measured)"
        return why, cost

    def _reject(self, reason: str, sample: int, rotation_deg: float, peak_dps: float, fields: dict) -> None:
        w = self.win
        self.reports.append({"name": w["name"], "track": self.k, "attempt": self.attempt, "accepted": False,
                             "reason": reason, "rotation_deg": rotation_deg, "peak_dps": peak_dps,
                             "hand": w.get("hand")})
        self.instruction = "The sensor may rest where it is; the redo starts from there."
        self.finish_fail(f"Track {self.k} rejected: {reason}." + self.keys(" r: redo the track."),
                         sample=sample, **fields)

    def _accept(self, track: dict, chk, end_idx: int, fields: dict, note: str = "") -> None:
        e = self.e
        self.reports.append({"name": track["step"], "track": self.k, "attempt": self.attempt, "accepted": True,
                             "reason": "", "rotation_deg": chk.rotation_deg, "peak_dps": chk.peak_dps,
                             "hand": self.win.get("hand"), "gravity_only": bool(fields.get("gravity_only"))})
        e.accepted_tracks.append(track)
        self._advise()
        n = self.n_accepted()
        adv = f" {self.advice['text'][0].upper()}{self.advice['text'][1:]}." if self.advice else ""
        head = f"Track {self.k} accepted: {chk.rotation_deg:.0f}° rotation, peak {chk.peak_dps:.0f} °/s.{note}"
        if n >= self.count:
            more = self.keys(f" e: an extra track ({self.extra_left()} allowed).") if self.extra_left() else ""
            msg = f"{head} {n} tracks{self.keys(': Enter to fit')}.{more}{adv}"
            self.instruction = "The tracks are done; the sensor may rest."
        else:
            msg = f"{head} {self.keys(f'Enter: track {self.k + 1}.')}{adv}"
            self.instruction = f"Leave the sensor as it is: track {self.k + 1} starts from this attitude."
        self.finish_ok(msg, sample=end_idx, **fields)
        if e.auto and n < self.count:
            self.k += 1
            self.attempt = 0
            e.later(self._ready)

    def _keep(self) -> None:
        """The operator keeps a magnetically disturbed track as gravity-only."""
        track, chk, end_idx, fields = self._mag_pending
        self._mag_pending = None
        self._fail_end = None  # not a failure after all
        if self.reports and not self.reports[-1]["accepted"]:
            self.reports.pop()
        self.e.event("input", action="keep_gravity_only", step=track["step"])
        self._accept(track, chk, end_idx, dict(fields, gravity_only=True), note=" Kept gravity-only.")

    def _advise(self) -> None:
        e = self.e
        st = e.fit_static()
        steps = [st] + ([e.attitude_step] if e.attitude_step else []) + list(e.accepted_tracks)
        try:
            last = max(int(s["end"]) for s in steps)
            b = e.batch(st["start"], last)
            _, fd = an.fit_data(b, steps, self.p.warmup.target_temp_c, st["start"])
            adv = an.advise(fd)
            self.advice = adv.to_dict()
            used = fd.used_tracks
            self.advice["equations"] = int(sum(2 if t.gravity_only else 3 for t in used))
            self.advice["tracks"] = len(used)
            self.advice["gravity_only"] = [t.name for t in used if t.gravity_only]
        except Exception as err:  # the advice is a help, never a reason to stop the session
            self.advice = {"sigmas": [], "undetermined": 12, "next_axis": None,
                           "text": f"no advice ({type(err).__name__}: {err})", "source": "none"}


# --- 7. Fit --------------------------------------------------------------------------------------


def _thermal_fit(batch, steps):
    """The warm-up's thermal model (gyro, accel, notes) for the session's profile, fitted in the
    fit's worker (as replay fits it); never a reason to fail the fit."""
    from .. import thermal

    try:
        return thermal.fit_own(batch, steps)
    except Exception as x:  # noqa: BLE001 - a bug in the thermal fit must not lose the calibration
        return None, None, [f"no thermal model from the warm-up: {type(x).__name__}: {x}"]


class FitStep(Step):
    key = "fit"
    kind = "fit"
    overridable = True
    holds_hand = True  # (--auto) an extra track the fit asks for starts where the last one ended

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.result = None
        self.details_table: dict | None = None
        self._job = 0

    def begin(self) -> None:
        e = self.e
        self.attempt += 1
        self.ms.clear()
        self.result = None
        self.details_table = None
        self.status = RUNNING
        self.phase = "FITTING"
        self.instruction = "The sensor may rest; the fit runs in a worker."
        self.message = f"Fitting {len(e.accepted_tracks)} tracks ({self.p.fit.method})…"
        self.open_event("fit", e.n, attempt=self.attempt)
        steps = [s for s in (e.warmup_step, e.static_step, e.attitude_step) if s] + list(e.accepted_tracks)
        last = max(int(s["end"]) for s in steps) if steps else e.n
        batch, drops = e.batch_held(0, last)  # without the head of a long static step (released)
        if drops:
            from ..replay import _remap

            steps = [dict(s, **{k: _remap(s[k], drops) for k in ("start", "end", "start_sample", "end_sample")
                                if k in s}) for s in steps]
        self._job += 1
        job = self._job
        kw = dict(method=self.p.fit.method, target_temp_c=self.p.warmup.target_temp_c,
                  min_tracks=self.p.fit.min_tracks, prior=self.p.fit.prior)
        e.emit(force=True)

        extra_left = e.step("tracks").extra_left()

        def work() -> None:
            try:
                short = an.fit_shortfall(batch, steps, target_temp_c=kw["target_temp_c"], min_tracks=kw["min_tracks"],
                                         extra_left=extra_left, auto=e.auto)
                if short is not None:
                    raise BenchtoolError(short)
                res, err = an.analyse_session(batch, steps, **kw), None
                res.thermal = _thermal_fit(batch, steps)
            except BenchtoolError as x:
                res, err = None, str(x)
            except Exception as x:  # a bug in the fit: report it, keep the session
                res, err = None, f"fit failed: {type(x).__name__}: {x}"
            e.post(lambda: self._done(job, res, err))

        if e.threaded:
            threading.Thread(target=work, name="fit-worker", daemon=True).start()
        else:
            work()

    def _done(self, job: int, res, err) -> None:
        if job != self._job or self.status != RUNNING:
            return
        e = self.e
        if err is not None:
            short = an.readable_fit_error(err)
            if short != err:
                e.event("warning", message=f"fit: {err}", step="fit")
            self.instruction = "The accepted tracks are kept: an extra track adds to them."
            self.finish_fail(short)
            return
        self.result = res
        e.analysis = res
        fr = res.fit
        for m in an.fit_measurements(fr, self.p):
            self.ms.add(m)
        self.details_table = an.fit_table(fr)
        self.instruction = ("Bias, scale and cross-coupling ± 1σ; each track's drift before and after the "
                            "calibration.")
        self.details_table["warnings"] = list(getattr(res, "warnings", []) or [])
        from .. import thermal

        th = getattr(res, "thermal", None)
        self.details_table["thermal"] = thermal.summary(th[0]) if th else None
        if th and th[2] and th[0] is None:
            self.details_table["thermal_note"] = th[2][0]
        e.update_meta(result={k: v for k, v in self.details_table.items() if k != "notes"})
        bad = first_failure(self.ms)
        pa = self.details_table.get("prior_advice")
        extra = e.step("tracks").extra_left()
        if bad is not None:
            lim = f" (limit {bad.limit_text()})" if bad.limit_text() else ""
            msg = f"{bad.label}: {bad.value_text()}{lim}"
            if pa:
                msg += f"; {pa}" + (self.keys(" (e: extra track)") if extra else "")
            self.finish_fail(msg + ".")
        else:
            msg = (f"Fit {fr.method}: residual {fr.residual_before_deg:.2f}° → {fr.residual_after_deg:.3f}° "
                   f"({fr.tracks_used} tracks).")
            if pa:
                msg += f" {pa[:1].upper()}{pa[1:]}" + (self.keys(" (e: extra track)") if extra else "") + "."
            self.finish_ok(msg + self.keys(" Enter: save."))

    def commands(self) -> list:
        c = []
        tracks = self.e.step("tracks")
        if self.status == DONE and tracks.extra_left() and (self.details_table or {}).get("prior_set"):
            c.append("extra")
        if self.status == FAILED:
            if tracks.extra_left():
                c.append("extra")
            if self.result is not None:
                c.append("override")
            c += ["redo", "fail"]
        return c

    def command(self, name: str, kw: dict) -> bool:
        if name == "extra" and self.status in (FAILED, DONE) and "extra" in self.commands():
            self.e.event("input", action="extra", step="fit")
            self.close_open_event("redo", "an extra track first")
            self.e.step("tracks").want_extra = True
            self.e.goto("tracks")
            return True
        return super().command(name, kw)

    def auto_failed(self, message: str) -> bool:
        tracks = self.e.step("tracks")
        if tracks.extra_left():
            self.e.warn(f"fit failed ({message}); adding an extra track")
            self.close_open_event("redo", "an extra track first")
            tracks.want_extra = True
            self.e.goto("tracks")
            return True
        return False


# --- 8. Save -------------------------------------------------------------------------------------


class SaveStep(Step):
    key = "save"
    kind = "save"

    def __init__(self, engine) -> None:
        super().__init__(engine)
        self.profile: dict | None = None
        self.diff: list = []
        self.previous: str | None = None
        self.saved_path: str | None = None

    def details(self) -> dict | None:
        if self.status == PENDING:
            return None
        return {"profile": self.saved_path, "diff": list(self.diff), "previous": self.previous,
                "capture": str(self.e.capture.path) if self.e.capture is not None else "",
                "serial": self.e.serial, "saved": self.saved_path is not None,
                "profiles_dir": str(self.e.profiles_dir)}

    def begin(self) -> None:
        from ..profiles import diff_profiles, load_profile

        e = self.e
        self.status = RUNNING
        self.phase = ""
        self.message = "Closing the capture…"
        self.open_event("save", e.n)
        e.stop_source()
        if e.analysis is None:  # a procedure without a fit (e.g. a noise run): no profile
            hint = self.p.extra.get("noise", {}).get("analysis") if isinstance(self.p.extra.get("noise"), dict) else None
            cw = e.capture
            where = str(cw.path) if cw is not None else "(no capture)"
            self.outcome = PASS
            self.status = DONE
            self.message = f"Capture {where} complete" + (f": analyse it with `{hint} {where}`." if hint else ".")
            self.close_open_event("pass")
            e.finish("pass")
            return
        sha = ""
        cw = e.capture
        if cw is not None:
            try:
                cw.sync()
            except (OSError, ValueError):
                pass
            h = hashlib.sha256()
            with open(cw.raw_path, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
            sha = h.hexdigest()
        else:
            sha = "0" * 64
        try:
            prof = an.build_profile(e.analysis, e.serial, sha, e.info,
                                    capture_path=str(cw.path.resolve()) if cw is not None else None, frames=e.n)
        except (BenchtoolError, KeyError, TypeError, ValueError) as err:
            self.finish_fail(f"cannot build the profile: {err}")
            return
        try:
            old = load_profile(e.profiles_dir, e.serial)
        except BenchtoolError:
            old = None
        th = getattr(e.analysis, "thermal", None)
        if th is not None:  # the bias(T) model from this session's warm-up (or the unit's wider one)
            from .. import thermal

            try:
                prof, _ = thermal.for_profile(prof, None, None, old, own=th)
            except (BenchtoolError, KeyError, TypeError, ValueError) as err:
                e.warn(f"the profile is saved without a thermal model: {err}")
        prof["session"] = {"outcome": "pass", "procedure": self.p.name,
                           "capture": str(cw.path) if cw is not None else "",
                           "overrides": [{"step": o["step"], "reason": o["reason"]} for o in e.overrides],
                           "auto": bool(e.auto)}
        self.profile = prof
        if old is not None:
            self.previous = str(old.get("created"))
            self.diff = [d for d in diff_profiles(old, prof)
                         if not d.split(":")[0] in ("created", "tool_version")]
        else:
            self.previous = None
            self.diff = []
        self.status = READY
        where = f"{e.profiles_dir}/{e.serial}/current.toml"
        self.instruction = f"Enter: save the profile as {where} (the previous one stays in its history)."
        self.message = ("No earlier profile for this unit." if old is None else
                        f"{len(self.diff)} values change from the profile of {self.previous}.")
        if e.auto:
            e.later(self.save)

    def commands(self) -> list:
        if self.status == READY:
            return ["next"]  # Enter: save (nothing to start here)
        if self.status == FAILED:
            return ["redo", "fail"]
        return []

    def command(self, name: str, kw: dict) -> bool:
        if name in ("start", "next") and self.status == READY:
            self.e.event("input", action="save", step="save")
            self.save()
            return True
        if name == "redo" and self.status == FAILED and self.profile is not None:
            self.status = READY
            self.save()
            return True
        return super().command(name, kw)

    def save(self) -> None:
        from ..profiles import save_profile

        e = self.e
        if self.status != READY:
            return
        try:
            path = save_profile(e.profiles_dir, self.profile)
        except BenchtoolError as err:
            self.finish_fail(f"cannot save the profile: {err}", close=False)
            return
        self.saved_path = str(path)
        e.profile_path = path
        e.profile = self.profile
        e.update_meta(profile=str(path))
        self.outcome = PASS
        self.status = DONE
        self.message = f"Saved {path}."
        self.close_open_event("pass", profile=str(path))
        e.finish("pass")
