"""Step 4, Static: the still noise capture (gyro bias, noise, ARW, temperature drift), in memory or
streamed to a spill for a long one.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ... import BenchtoolError
from ...sensors import adis16405 as adis
from .. import analysis as an
from ..measure import Limit, Measurement, first_failure
from .still import StillStep


class StaticStep(StillStep):
    key = "static"

    def _start(self) -> None:
        super()._start()
        from ...noise import LiveAllan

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
        from ...fit.common import noise_density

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
        from ...noise import Spill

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
        from ... import noise
        from ...noise import _spill_block_means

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
    from ... import noise
    from ...fit.common import noise_density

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
