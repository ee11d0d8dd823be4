"""Step 3, Warm-up: the sensor's temperature settles at the procedure's target.
"""

from __future__ import annotations

import numpy as np

from .. import analysis as an
from ..measure import FAIL, INFO, MARGINAL, Limit, Measurement
from ..state import FAILED, RUNNING
from .base import Step


class WarmupStep(Step):
    key = "warmup"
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
        # (sample-exact, simulated hand) the sensor streams at most LOOKAHEAD_S past what the session has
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
        need = 1.5 * self.e.sensor_model.temp_c_per_lsb / (hi / 60.0) if hi else 0.0
        return max(w.stability_window_s, need)

    def _band(self, T: float) -> bool:
        """In the target band, with hysteresis of half a TEMP_OUT step at either edge: a reading
        must be half a step inside the band to enter it and half a step outside to leave it."""
        lim = self.p.warmup.limits.get("temperature_c")
        if lim is None:
            return True
        h = 0.5 * self.e.sensor_model.temp_c_per_lsb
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
                                      note=f"within half a TEMP_OUT step ({self.e.sensor_model.temp_c_per_lsb:g} °C) of the band")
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
        if abs(f[1] / 60.0 * sw) <= self.e.sensor_model.temp_c_per_lsb:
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
