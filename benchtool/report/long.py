"""The report of a long capture (a session whose static step outlasts what the fit reads: an
overnight noise run) in memory independent of its length.

One streamed decode (:func:`open_long`) gives both what the fit reads (the batch
``benchtool replay`` keeps: every sample but the long static step's head) and a spill of the
whole capture to temporary files of the wire's integers (:class:`benchtool.noise.Spill`). From the
spill, in chunks: the static step's noise (the streamed noise report, :func:`noise_report_spill`:
the same Allan deviation as ``benchtool noise``), the per-axis envelope of Fig. 1 over the whole
static step, and the temperature over the whole session (envelope, running mean, start / end /
range), as the in-memory report draws them (:class:`EnvelopeSum` gives :func:`envelope`'s
columns from pieces).
"""

from __future__ import annotations

import numpy as np

from .data import NCOLS


class EnvelopeSum:
    """:func:`benchtool.report.data.envelope` of a series fed in sorted pieces, over a known
    ``[x0, x1]`` and ``ncols`` columns: per column the minimum, maximum, sum and count of
    ``y`` ((N,) or (N, k)); :meth:`result` gives what ``envelope`` gives for the whole series
    (the means to rounding)."""

    def __init__(self, x0: float, x1: float, ncols: int, k: int | None = None) -> None:
        self.x0, self.x1, self.ncols = float(x0), float(x1), int(ncols)
        shape = (self.ncols,) if k is None else (self.ncols, k)
        self.lo = np.full(shape, np.inf)
        self.hi = np.full(shape, -np.inf)
        self.s = np.zeros(shape)
        self.cnt = np.zeros(self.ncols, np.int64)

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        if not x.shape[0]:
            return
        y = np.asarray(y, float)
        span = self.x1 - self.x0
        col = np.floor((np.asarray(x, float) - self.x0) * (self.ncols / span)).astype(np.int64) if span > 0 \
            else np.zeros(x.shape[0], np.int64)
        np.clip(col, 0, self.ncols - 1, out=col)
        starts = np.flatnonzero(np.concatenate(([True], col[1:] != col[:-1])))
        c = col[starts]
        self.lo[c] = np.minimum(self.lo[c], np.minimum.reduceat(y, starts, axis=0))
        self.hi[c] = np.maximum(self.hi[c], np.maximum.reduceat(y, starts, axis=0))
        self.s[c] += np.add.reduceat(y, starts, axis=0)
        self.cnt[c] += np.diff(np.concatenate((starts, [x.shape[0]])))

    def result(self, mean: bool = False):
        c = np.flatnonzero(self.cnt > 0)
        xc = self.x0 + (c + 0.5) * ((self.x1 - self.x0) / self.ncols)
        gap = np.flatnonzero(np.diff(c) > 1)
        if mean:
            cnt = self.cnt[c]
            m = self.s[c] / (cnt if self.s.ndim == 1 else cnt[:, None])
            if gap.size:
                xc = np.insert(xc, gap + 1, np.nan)
                m = np.insert(m, gap + 1, np.nan, axis=0)
            return xc, m
        X = np.repeat(xc, 2)
        Y = np.empty((2 * c.shape[0],) + self.lo.shape[1:])
        Y[0::2], Y[1::2] = self.lo[c], self.hi[c]
        if gap.size:
            ins = 2 * (gap + 1)
            X = np.insert(X, ins, np.nan)
            Y = np.insert(Y, ins, np.nan, axis=0)
        return X, Y


class LongCapture:
    """What :func:`open_long` read: ``batch`` / ``stats`` / ``info`` / ``steps`` / ``note`` as
    :func:`benchtool.replay._decode_for_fit` returns them, and ``spill`` (the whole capture; close
    it with :meth:`close`). ``n_total`` samples over ``duration_s``."""

    def __init__(self, cap, trimmed, spill) -> None:
        self.cap = cap
        self.batch, self.stats, self.info, self.steps, self.note = trimmed
        self.spill = spill
        self.n_total = spill.n
        self._t_us = None

    def close(self) -> None:
        self.spill.close()

    def times(self, i0: int = 0, i1: int | None = None):
        """``(start sample, t_s)`` chunks of the session time (s since the first sample: the
        in-memory ``(t_us - t_us[0]) 1e-6``) of samples ``i0..i1``, from the spill's timestamp
        steps (the first sample's step is 0)."""
        sp = self.spill
        i1 = sp.n if i1 is None else int(i1)
        run = 0
        for _, d in sp.iter_chunks("dt", 0, int(i0)):
            run += int(d.sum(dtype=np.int64))
        for a, d in sp.iter_chunks("dt", int(i0), i1):
            c = np.cumsum(d, dtype=np.int64)
            c += run
            run = int(c[-1])
            yield a, c * 1e-6

    @property
    def duration_s(self) -> float:
        if self._t_us is None:
            self._t_us = 0.0
            for _, t in self.times():
                self._t_us = float(t[-1])
        return self._t_us

    def time_at(self, positions) -> dict:
        """{sample position: session time (s)} for the given positions (clipped to the data)."""
        want = sorted({min(max(int(p), 0), self.n_total - 1) for p in positions})
        out = {}
        k = 0
        for a, t in self.times():
            while k < len(want) and want[k] < a + t.shape[0]:
                out[want[k]] = float(t[want[k] - a])
                k += 1
        return out

    def temperature(self) -> dict:
        """The whole session's temperature as the in-memory report draws and tabulates it: the
        min/max envelope (``X``, ``Y``), the running mean (``xm``, ``ym``), the means of the first
        and last ``k`` samples (``k`` = one second), the range."""
        sp = self.spill
        dur = self.duration_s or 1.0
        env = EnvelopeSum(0.0, dur, NCOLS)
        envm = EnvelopeSum(0.0, dur, min(NCOLS // 3, max(20, int(dur))))
        fs = (self.n_total - 1 + self.stats.dropped) / dur if self.n_total > 1 and dur > 0 else float("nan")
        k = max(1, int(round(fs))) if np.isfinite(fs) else 1
        head = tail = None
        lo, hi = np.inf, -np.inf
        for (a, t), (_, T) in zip(self.times(), sp.iter_chunks("temp", 0, sp.n)):
            T = sp.sensor.temp_c(T.astype(float))
            env.add(t, T)
            envm.add(t, T)
            lo, hi = min(lo, float(T.min())), max(hi, float(T.max()))
            if a == 0:
                head = T[:k]
            tail = T[-k:] if tail is None or T.shape[0] >= k else np.concatenate((tail, T))[-k:]
        X, Y = env.result()
        xm, ym = envm.result(mean=True)
        return {"X": X, "Y": Y, "xm": xm, "ym": ym, "start_c": float(head.mean()), "end_c": float(tail.mean()),
                "min_c": lo, "max_c": hi, "fs": fs}

    def static_envelope(self, i0: int, i1: int) -> dict:
        """Fig. 1 of the static step ``i0..i1``: per gyro axis the envelope over the time since
        the step's first sample, the step's length (s) and mean temperature."""
        sp = self.spill
        at = self.time_at([i0, i1 - 1])
        t_first = at[min(max(i0, 0), self.n_total - 1)]
        last = at[min(max(i1 - 1, 0), self.n_total - 1)] - t_first
        env = EnvelopeSum(0.0, last, NCOLS, 3)
        tsum = 0
        for a, t in self.times(i0, i1):
            b = min(i1, a + t.shape[0])
            g = np.stack([sp.read(k, a, b) for k in ("gx", "gy", "gz")], axis=1) * sp.gyro_dps_per_lsb
            env.add(t - t_first, g)
            tsum += int(sp.read("temp", a, b).sum(dtype=np.int64))
        X, Y = env.result()
        n = i1 - i0
        return {"X": X, "Y": Y, "length_s": last, "n": n, "temp_c": float(sp.sensor.temp_c(tsum / n)) if n else float("nan")}


def open_long(cap):
    """A :class:`LongCapture` of a session whose static step is longer than the fit reads (one
    streamed decode), or None for any other capture (read in memory as before)."""
    if not getattr(cap, "is_session", False) or getattr(cap, "is_imported", False):
        return None
    from ..noise.spill import Spill
    from ..replay import _decode_for_fit

    sp = Spill()
    try:
        trimmed = _decode_for_fit(cap, on_batch=sp.add)
        if trimmed is None:
            sp.close()
            return None
        sp.flush()
    except BaseException:
        sp.close()
        raise
    return LongCapture(cap, trimmed, sp)
