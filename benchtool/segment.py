"""Rest detection; the static capture and the tracks of a session, from its steps or automatically.

Rest detection
    Short sliding windows (``window_s``, 0.2 s by default, so it works at any sample rate) of the
    gyro and accelerometer; for each window the summed per-axis variance of both sensors and the
    gyro's mean (vectorised: sums over quarter-window blocks, see :class:`RestDetector`). The
    noise floors come from the data themselves: from the static capture when one is given, else
    robustly from the quietest windows (a low quantile of the window variances, corrected for the
    chi-square spread of a variance estimate).
    A window is still when both variances are within ``k`` standard errors of their floors and the
    gyro's mean is within ``k`` standard errors of the resting bias (which catches slow smooth
    turns that do not raise the variance). A sample is at rest only if every window containing it
    is still, so the detected rests stop short of the motion by up to a window (what of a smooth
    motion's start and end is below the noise turns < 0.002 deg: checked in the tests). Rests
    shorter than ``min_rest_s`` are dropped; gaps shorter than half a window are closed.

Segments
    :func:`from_steps` uses a session's steps (``{"step", "kind", "start", "end"}`` sample indices,
    from its events): the static step gives the static capture (its longest still stretch); each
    track step spans rest -> motion -> rest and its rests are found inside it (first and last still
    stretch); a ``poses`` step (many poses) gives a track per motion between consecutive rests. :func:`auto` segments a bare dump: the heater ramp is skipped (only data at the target
    temperature, settled, are used), the static capture is the first long still interval, and the
    tracks are the (rest, motion, rest) triples between consecutive rests after it; a rest shared by
    two tracks is split in halves so that no sample serves twice. A hand that pauses (still for
    at least ``min_rest_s``, 1 s) in the middle of a track makes two tracks of it there; a shorter
    pause stays inside the motion.

Both return :class:`Segments` (absolute sample slices) and raise a clear BenchtoolError without a
static capture or with fewer than ``min_tracks`` usable tracks (``Segments.require``). The 3-D fit
needs at least 3 tracks (9 equations for the 9 scale and cross-coupling parameters); it checks that
itself (``benchtool.fit.threed.fit(min_tracks=3)``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from . import BenchtoolError
from .batch import SampleBatch

TARGET_TEMP_C = 34.0


# --- data types ----------------------------------------------------------------------------------


@dataclass
class TrackSegment:
    """One track: still rest, motion, still rest (sample index slices into the batch).

    ``rest_before`` / ``rest_after`` are None when the track has no still stretch there; the fit
    then rejects the track with ``reason``."""

    name: str
    rest_before: slice | None
    motion: slice | None
    rest_after: slice | None
    span: slice | None = None  # the whole track step (or triple) in the batch
    reason: str | None = None  # set when the track cannot be used (no rest at start/end)
    notes: list = field(default_factory=list)
    # who kept the track gravity-only in the session, at a magnetic disturbance (its step's
    # ``gravity_only``, :func:`kept_gravity_only_by`): the fit takes it so, whatever its own check
    kept_gravity_only: str | None = None

    @property
    def usable(self) -> bool:
        return self.reason is None and self.rest_before is not None and self.rest_after is not None

    def to_dict(self) -> dict:
        s = lambda x: None if x is None else [int(x.start), int(x.stop)]  # noqa: E731
        return {"name": self.name, "rest_before": s(self.rest_before), "motion": s(self.motion),
                "rest_after": s(self.rest_after), "span": s(self.span), "reason": self.reason,
                "notes": list(self.notes), "kept_gravity_only": self.kept_gravity_only}


@dataclass
class NoiseFloor:
    """Per-sample noise levels the rest detection used (sum over the three axes)."""

    gyro_var_dps2: float
    accel_var_g2: float
    gyro_bias_dps: np.ndarray
    window: int
    source: str  # "static capture" or "quietest windows"


@dataclass
class Segments:
    """What the fit uses: the static capture, the tracks, and the temperature they were taken at."""

    static: slice | None
    tracks: list  # [TrackSegment]
    temperature_c: float
    warmup_end: int
    extra_rests: list = field(default_factory=list)  # [(name, slice)] other still steps (bias only)
    rests: list = field(default_factory=list)  # every rest interval detected (slices), for reports
    sample_rate_hz: float = float("nan")
    noise: NoiseFloor | None = None
    notes: list = field(default_factory=list)
    warnings: list = field(default_factory=list)
    # (batch, first index, view of the batch from that index): units already converted, for FitData
    _view: tuple | None = field(default=None, repr=False, compare=False)

    def view_of(self, batch) -> tuple:
        """(offset, arrays source) for ``batch``: the segmenter's view when it covers ``batch``."""
        if self._view is not None and self._view[0] is batch:
            return self._view[1], self._view[2]
        return 0, batch

    def for_fit(self, batch) -> tuple:
        """What the fit reads, handed over once: (offset, arrays source, these segments in the
        source's indices) for ``batch`` (:meth:`view_of`, :meth:`shifted`)."""
        off, src = self.view_of(batch)
        return off, src, self.shifted(off)

    def shifted(self, off: int) -> "Segments":
        """A shallow copy of the segments with every slice moved by -off (into a view's indices)."""
        if off == 0:
            return self
        mv = lambda x: None if x is None else slice(x.start - off, x.stop - off)  # noqa: E731
        out = copy.copy(self)
        out.static = mv(self.static)
        out.tracks = [TrackSegment(t.name, mv(t.rest_before), mv(t.motion), mv(t.rest_after), mv(t.span), t.reason,
                                   list(t.notes), t.kept_gravity_only) for t in self.tracks]
        out.extra_rests = [(n, mv(sl)) for n, sl in self.extra_rests]
        return out

    @property
    def usable_tracks(self) -> list:
        return [t for t in self.tracks if t.usable]

    def require(self, min_tracks: int = 1) -> "Segments":
        """Raise a clear BenchtoolError without a static capture or with too few usable tracks."""
        if self.static is None:
            raise BenchtoolError("no static capture found: the bias needs a still stretch at the target "
                                 "temperature before the tracks")
        n = len(self.usable_tracks)
        if n < min_tracks:
            bad = "; ".join(f"{t.name}: {t.reason}" for t in self.tracks if not t.usable)
            raise BenchtoolError(f"only {n} usable track(s), at least {min_tracks} needed"
                                 + (f" ({bad})" if bad else ""))
        return self

    def to_dict(self) -> dict:
        s = lambda x: None if x is None else [int(x.start), int(x.stop)]  # noqa: E731
        return {"static": s(self.static), "tracks": [t.to_dict() for t in self.tracks],
                "temperature_c": self.temperature_c, "warmup_end": int(self.warmup_end),
                "extra_rests": [[n, s(x)] for n, x in self.extra_rests],
                "rests": [s(r) for r in self.rests], "sample_rate_hz": self.sample_rate_hz,
                "notes": list(self.notes), "warnings": list(self.warnings)}


# --- helpers ---------------------------------------------------------------------------------------


def sample_rate_hz(batch: SampleBatch) -> float:
    """Mean sample rate from the timestamps: the median step (robust to gaps and jitter), over up to
    eight stretches of 2048 samples spread through the batch."""
    t = np.asarray(batch.t_us)
    n = len(t)
    if n < 2:
        return float("nan")
    if n <= 16384:
        d = np.diff(t)
    else:
        starts = np.linspace(0, n - 2049, 8).astype(int)
        d = np.concatenate([np.diff(t[s:s + 2049]) for s in starts])
    return 1e6 / float(np.median(d))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of the runs of True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[0::2].tolist(), d[1::2].tolist()))


class RestDetector:
    """Sliding-window statistics of one batch, computed once (vectorised) and reused.

    The batch is cut into blocks of a quarter window; a window is 4 consecutive blocks, so the
    statistics of every window come from the sums of values and squares of its blocks (one pass
    over the samples, then a few array additions). Rest boundaries have the resolution of a block
    (50 ms by default). Only the part of the batch in ``span`` is touched (converted to units)."""

    def __init__(self, batch: SampleBatch, window_s: float = 0.2, fs: float | None = None,
                 span: slice | None = None) -> None:
        self.batch = batch
        self.fs = fs or sample_rate_hz(batch)
        n = len(batch)
        self.s0 = 0 if span is None else max(0, span.start or 0)
        s1 = n if span is None or span.stop is None else min(n, span.stop)
        # the span's own view of the batch: only its samples are converted to units (a session's
        # warm-up, most of a capture, never is); FitData reuses it through Segments
        self.sub = batch[self.s0:s1] if (self.s0, s1) != (0, n) else batch
        self.bsz = max(2, int(round(window_s * self.fs / 4)))
        self.W = 4 * self.bsz
        nb = max(0, s1 - self.s0) // self.bsz
        self.nb = nb
        g = self.sub.gyro_dps[: nb * self.bsz]
        a = self.sub.accel_g[: nb * self.bsz]
        step = max(1, len(g) // 1024)
        self.g_off = np.median(g[::step], axis=0) if len(g) else np.zeros(3)
        self.a_off = np.median(a[::step], axis=0) if len(a) else np.zeros(3)
        # block sums of the centred values and their squares; window sums add adjacent blocks (no
        # long cumulative sums: exact even for very quiet sensors)
        self.s1 = np.empty((nb, 6))
        self.s2 = np.empty((nb, 6))
        for k, (x, off) in enumerate(((g, self.g_off), (a, self.a_off))):
            xc = (x - off).reshape(nb, self.bsz, 3)
            self.s1[:, 3 * k:3 * k + 3] = np.einsum("ijk->ik", xc)
            self.s2[:, 3 * k:3 * k + 3] = np.einsum("ijk,ijk->ik", xc, xc)

    def sums(self, b0: int, b1: int):
        """(count, sum, sum of squares) over blocks [b0, b1) (offsets removed)."""
        return (b1 - b0) * self.bsz, self.s1[b0:b1].sum(axis=0), self.s2[b0:b1].sum(axis=0)

    def windows(self, b0: int, b1: int):
        """Per window starting at blocks b0..b1-4: gyro mean (offset restored), summed variances."""
        n = b1 - b0 - 3
        s1 = self.s1[b0:b0 + n] + self.s1[b0 + 1:b0 + 1 + n] + self.s1[b0 + 2:b0 + 2 + n] + self.s1[b0 + 3:b0 + 3 + n]
        s2 = self.s2[b0:b0 + n] + self.s2[b0 + 1:b0 + 1 + n] + self.s2[b0 + 2:b0 + 2 + n] + self.s2[b0 + 3:b0 + 3 + n]
        W = self.W
        mean = s1 / W
        var = np.maximum(s2 / W - mean * mean, 0.0) * (W / (W - 1.0))
        return mean[:, :3] + self.g_off, var[:, :3].sum(axis=1), var[:, 3:].sum(axis=1)

    def block_range(self, sl: slice | None) -> tuple[int, int]:
        """Blocks wholly inside the absolute sample slice ``sl``."""
        if sl is None:
            return 0, self.nb
        s = (sl.start or 0) - self.s0
        e = self.nb * self.bsz if sl.stop is None else sl.stop - self.s0
        return max(0, -(-s // self.bsz)), max(0, min(self.nb, e // self.bsz))

    def noise(self, sl: slice | None = None) -> NoiseFloor:
        """Floors from a known still stretch, or from the quietest windows of the batch."""
        if sl is not None:
            b0, b1 = self.block_range(sl)
            if b1 - b0 >= 2:
                n, s1, s2 = self.sums(b0, b1)
                mean = s1 / n
                var = (s2 / n - mean * mean) * (n / (n - 1.0))
                return NoiseFloor(float(var[:3].sum()), float(var[3:].sum()), mean[:3] + self.g_off, self.W,
                                  "static capture")
        gm, gv, av = self.windows(0, self.nb)
        dof = 3.0 * (self.W - 1)
        corr = 1.0 - 1.645 * math.sqrt(2.0 / dof)  # the 5 % quantile of a variance estimate
        gfl = float(np.quantile(gv, 0.05)) / corr
        afl = float(np.quantile(av, 0.05)) / corr
        lim = 1 + 3 * math.sqrt(2 / dof)
        quiet = (gv < gfl * lim) & (av < afl * lim)
        bias = np.median(gm[quiet], axis=0) if quiet.any() else np.median(gm, axis=0)
        return NoiseFloor(gfl, afl, bias, self.W, "quietest windows")

    def rests(self, sl: slice | None = None, *, noise: NoiseFloor | None = None, k: float = 6.0,
              min_rest_s: float = 0.5) -> list[slice]:
        """Still intervals (absolute sample slices) inside ``sl``."""
        noise = noise or self.noise(None)
        b0, b1 = self.block_range(sl)
        if b1 - b0 < 4:
            return []
        gm, gv, av = self.windows(b0, b1)
        dof = 3.0 * (self.W - 1)
        rel = k * math.sqrt(2.0 / dof)
        still = (gv <= noise.gyro_var_dps2 * (1 + rel)) & (av <= noise.accel_var_g2 * (1 + rel))
        sig_axis = math.sqrt(noise.gyro_var_dps2 / 3.0 / self.W)
        still &= (np.abs(gm - noise.gyro_bias_dps) <= k * sig_axis).all(axis=1)
        # block j is at rest only if every window containing it (starting at j-3..j) is still
        nbk = b1 - b0
        fail = np.concatenate([[0], np.cumsum(~still)])  # windows start at 0..nbk-4
        j = np.arange(nbk)
        lo = np.clip(j - 3, 0, len(still))
        hi = np.clip(j + 1, 0, len(still))
        rest = (fail[hi] - fail[lo]) == 0
        merged: list[list[int]] = []
        for s, e in _runs(rest):
            if merged and s - merged[-1][1] < 2:  # close gaps shorter than half a window
                merged[-1][1] = e
            else:
                merged.append([s, e])
        mn = max(1, int(round(min_rest_s * self.fs)))
        out = [slice(self.s0 + (b0 + s) * self.bsz, self.s0 + (b0 + e) * self.bsz) for s, e in merged]
        return [r for r in out if r.stop - r.start >= mn]


def noise_floor(batch: SampleBatch, sl: slice | None = None, window_s: float = 0.2,
                fs: float | None = None) -> NoiseFloor:
    """Noise floors from a known still stretch (``sl``), or from the quietest windows of the batch."""
    return RestDetector(batch, window_s, fs).noise(sl)


def rest_intervals(batch: SampleBatch, sl: slice | None = None, *, noise: NoiseFloor | None = None,
                   window_s: float = 0.2, k: float = 6.0, min_rest_s: float = 0.5,
                   fs: float | None = None) -> list[slice]:
    """Still intervals (absolute sample slices) inside ``sl`` (default: the whole batch)."""
    return RestDetector(batch, window_s, fs).rests(sl, noise=noise, k=k, min_rest_s=min_rest_s)


# --- temperature ---------------------------------------------------------------------------------

TEMP_LSB_C = 0.14  # TEMP_OUT resolution when the batch names no model (an imported recording); else its sensor's
TEMP_WINDOW_S = 12.0  # regression window of the temperature's level and slope
TEMP_RATE_HZ = 10.0  # the temperature is judged on block means at about this rate


def effective_target(batch, target_temp_c: float | None) -> float | None:
    """The target temperature to gate on: None (no gating) for a recording with no heater target,
    i.e. an imported one (a batch of physical arrays: another IMU, warmed by nobody) or one with no
    temperature measured at all; else ``target_temp_c``."""
    if target_temp_c is None or getattr(batch, "is_physical", False):
        return None
    T = np.asarray(batch.temp_c[:: max(1, len(batch) // 4096)], float)
    return target_temp_c if np.isfinite(T).any() else None


def _moving_mean(x: np.ndarray, W: int) -> np.ndarray:
    """Centred moving mean, same length (shorter windows at the ends)."""
    n = len(x)
    c = np.concatenate([[0.0], np.cumsum(x)])
    i = np.arange(n)
    lo = np.clip(i - W // 2, 0, n)
    hi = np.clip(i + W // 2 + 1, 0, n)
    return (c[hi] - c[lo]) / (hi - lo)


def _moving_median(x: np.ndarray, W: int) -> np.ndarray:
    """Centred moving median over ``W`` (odd) points, same length (edges padded with the end values)."""
    if W <= 1 or len(x) < 3:
        return np.asarray(x, float)
    h = W // 2
    xp = np.concatenate([np.full(h, x[0]), x, np.full(h, x[-1])])
    return np.median(np.lib.stride_tricks.sliding_window_view(xp, 2 * h + 1), axis=1)


@dataclass
class TemperatureState:
    """How the temperature of a recording behaves (see :func:`temperature_state`).

    ``t_s``/``level_c``/``slope_c_per_s`` at about :data:`TEMP_RATE_HZ` (block means, a moving
    median against glitches, then a centred regression over ``window_s``); ``settled`` per point,
    with hysteresis; ``regions``: settled [start, stop) index pairs of the points (momentary
    excursions closed); ``stalled``: never at the target, the regions are the flat stretches."""

    t_s: np.ndarray
    level_c: np.ndarray
    slope_c_per_s: np.ndarray
    settled: np.ndarray
    regions: list
    stalled: bool
    target_c: float
    tol_c: float
    q: int  # samples per point

    def region_temperature_c(self, k: int) -> float:
        a, b = self.regions[k]
        return float(np.median(self.level_c[a:b]))


def temperature_state(t_s, temp_c, target_c: float = TARGET_TEMP_C, tol_c: float = 0.5, *,
                      max_slope_c_per_s: float = 0.01, window_s: float = TEMP_WINDOW_S,
                      lsb_c: float = TEMP_LSB_C, blip_s: float = 30.0, q: int = 1) -> TemperatureState:
    """Judge a temperature series (``t_s``, ``temp_c``: any rate; pass ``q`` samples per point when
    they are already block means) the way the sensor reports it: in ``lsb_c`` steps (0.14 °C on
    the ADIS16405) with noise.

    Level and slope come from a centred least-squares line over ``window_s`` (12 s: a single
    0.14 °C step inside the window reads as at most 0.0175 °C/s, below the exit threshold), after
    a moving median over 1.5 s (a glitch reading is not a change of temperature). Hysteresis: a
    point enters "settled" when the level is within ``tol_c`` of the target and the slope at most
    ``max_slope_c_per_s``; it leaves only when the level is more than one LSB beyond ``tol_c`` or
    the slope above twice the limit. Excursions shorter than ``blip_s`` plus the window (what one
    blip costs the regression) do not end a settled region. A series never within ``tol_c`` of
    the target (a heater that stalls short, or overshoots) is judged by the slope alone
    (``stalled``)."""
    t = np.asarray(t_s, float)
    x = np.asarray(temp_c, float)
    ok = np.isfinite(x) & np.isfinite(t)
    if not ok.all():
        t, x = t[ok], x[ok]
    m = len(x)
    if m == 0:
        e = np.zeros(0)
        return TemperatureState(e, e, e, np.zeros(0, bool), [], False, float(target_c), float(tol_c), q)
    dt = float(np.median(np.diff(t))) if m > 1 else 1.0
    dt = dt if dt > 0 else 1.0
    x = _moving_median(x, max(1, int(round(1.5 / dt)) | 1))
    t0 = t[0]
    tr = t - t0
    xr = x - float(np.median(x))
    c = lambda v: np.concatenate([[0.0], np.cumsum(v)])  # noqa: E731
    S1, St, Sx, Stt, Stx = c(np.ones(m)), c(tr), c(xr), c(tr * tr), c(tr * xr)
    lo = np.searchsorted(tr, tr - 0.5 * window_s, "left")
    hi = np.searchsorted(tr, tr + 0.5 * window_s, "right")
    n = S1[hi] - S1[lo]
    st, sx, stt, stx = St[hi] - St[lo], Sx[hi] - Sx[lo], Stt[hi] - Stt[lo], Stx[hi] - Stx[lo]
    den = n * stt - st * st
    with np.errstate(invalid="ignore", divide="ignore"):
        slope = np.where(den > 1e-12, (n * stx - st * sx) / np.where(den > 1e-12, den, 1.0), 0.0)
    # the line's value at each point itself (the level), not the window's mean (lags at the ends)
    level = (sx - slope * st) / n + slope * tr + float(np.median(x))
    dev = np.abs(level - target_c)
    flat = np.abs(slope) <= max_slope_c_per_s
    steep = np.abs(slope) > 2.0 * max_slope_c_per_s
    stalled = not bool(((dev <= tol_c) & flat).any())
    if stalled:
        enter, leave = flat, steep
    else:
        enter, leave = (dev <= tol_c) & flat, (dev > tol_c + lsb_c) | steep
    ev = np.where(enter, 1, np.where(leave, -1, 0))
    idx = np.where(ev != 0, np.arange(m), -1)
    last = np.maximum.accumulate(idx)
    settled = (last >= 0) & (ev[np.maximum(last, 0)] == 1)
    runs = _runs(settled)
    gap = blip_s + window_s
    merged: list[list[int]] = []
    for a, b in runs:
        if merged and tr[a] - tr[merged[-1][1] - 1] <= gap:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    if not ok.all():  # back to the indices of the input
        where = np.flatnonzero(ok)
        merged = [[int(where[a]), int(where[b - 1]) + 1] for a, b in merged]
        full = lambda v, fill: np.where(ok, np.interp(np.arange(len(ok)), where, v), fill)  # noqa: E731
        t, level, slope = np.asarray(t_s, float), full(level, np.nan), full(slope, np.nan)
        s2 = np.zeros(len(ok), bool)
        s2[where] = settled
        settled = s2
    return TemperatureState(t, level, slope, settled, [tuple(r) for r in merged], stalled, float(target_c),
                            float(tol_c), int(q))


def batch_temperature_state(batch: SampleBatch, target_temp_c: float = TARGET_TEMP_C, temp_tol_c: float = 0.5,
                            max_slope_c_per_s: float = 0.01, fs: float | None = None, **kw) -> TemperatureState:
    """:func:`temperature_state` of a batch, on block means of about 0.1 s (``q`` samples each)."""
    fs = fs or sample_rate_hz(batch)
    if getattr(batch, "sensor", None) is not None:
        kw.setdefault("lsb_c", batch.sensor.temp_c_per_lsb)
    n = len(batch)
    q = int(max(1, round(fs / TEMP_RATE_HZ))) if math.isfinite(fs) else 1
    nb = n // q
    if nb < 2:
        q, nb = 1, n
    T = np.asarray(batch.temp_c[: nb * q], float).reshape(nb, q).mean(axis=1)
    t = np.asarray(batch.t_s[: nb * q], float).reshape(nb, q).mean(axis=1)
    return temperature_state(t, T, target_temp_c, temp_tol_c, max_slope_c_per_s=max_slope_c_per_s, q=q, **kw)


def settled_mask(batch: SampleBatch, target_temp_c: float = TARGET_TEMP_C, temp_tol_c: float = 0.5,
                 max_slope_c_per_s: float = 0.01, fs: float | None = None):
    """(mask of samples settled at the target temperature, level °C, slope °C/s), per sample
    (:func:`batch_temperature_state` expanded back; the tail past the last full block takes the
    last block's values). Regions closed over momentary excursions count as settled."""
    st = batch_temperature_state(batch, target_temp_c, temp_tol_c, max_slope_c_per_s, fs)
    n = len(batch)
    q = st.q
    ok = np.zeros(len(st.settled), bool)
    if not st.stalled:
        for a, b in st.regions:
            ok[a:b] = True
    rep = lambda x: np.concatenate([np.repeat(x, q), np.full(max(0, n - len(x) * q), x[-1] if len(x) else 0)])[:n]  # noqa: E731
    return rep(ok), rep(st.level_c), rep(st.slope_c_per_s)


# --- from steps ----------------------------------------------------------------------------------


def _step_slice(st: dict, n: int) -> slice:
    return slice(max(0, int(st["start"])), min(n, int(st["end"])))


def _split_track(name: str, span: slice, rests: list[slice], fs: float, edge_s: float = 1.0) -> TrackSegment:
    """A track from the rests found inside its span: the first and the last still stretch."""
    if not rests:
        return TrackSegment(name, None, None, None, span, "no rest at start")
    edge = int(round(edge_s * fs))
    if len(rests) == 1:
        r = rests[0]
        before = r.start - span.start
        after = span.stop - r.stop
        if after > before:
            return TrackSegment(name, r, slice(r.stop, span.stop), None, span, "no rest at end")
        return TrackSegment(name, None, slice(span.start, r.start), r, span, "no rest at start")
    rb, ra = rests[0], rests[-1]
    tr = TrackSegment(name, rb, slice(rb.stop, ra.start), ra, span)
    if rb.start - span.start > edge:
        tr.notes.append(f"motion before the first rest ({(rb.start - span.start) / fs:.1f} s) not used")
    if span.stop - ra.stop > edge:
        tr.notes.append(f"motion after the last rest ({(span.stop - ra.stop) / fs:.1f} s) not used")
    if len(rests) > 2:
        tr.notes.append(f"{len(rests) - 2} still stretch(es) inside the motion")
    return tr


def _tracks_between(rests: list[slice], name: str, sep: str = ".") -> list[TrackSegment]:
    """One track per motion between two consecutive rests; a rest between two tracks is split in
    halves (the end of one, the start of the next), so that no sample serves twice."""
    out = []
    for i in range(len(rests) - 1):
        rb, ra = rests[i], rests[i + 1]
        if i > 0:
            rb = slice((rb.start + rb.stop) // 2, rb.stop)
        if i + 1 < len(rests) - 1:
            ra = slice(ra.start, (ra.start + ra.stop) // 2)
        out.append(TrackSegment(f"{name}{sep}{i + 1}", rb, slice(rests[i].stop, rests[i + 1].start), ra,
                                slice(rb.start, ra.stop)))
    return out


def _grow_static(det: RestDetector, static: slice, settled: slice, steps: list, ssl: slice,
                 noise: NoiseFloor, min_rest_s: float, fs: float) -> tuple[slice, str | None]:
    """The still stretch ``static`` lies in, inside ``settled`` and ending before the first track or
    poses step after the static step (whose own rest is that track's)."""
    nxt = [int(s["start"]) for s in steps if s.get("kind") in ("track", "poses") and int(s["start"]) >= ssl.start]
    stop = min([settled.stop] + nxt)
    lo = max(settled.start, det.s0)
    if stop <= lo:
        return static, None
    mid = (static.start + static.stop) // 2
    for r in det.rests(slice(lo, stop), noise=noise, min_rest_s=min_rest_s):
        if r.start <= mid < r.stop:
            g = slice(min(r.start, static.start), min(max(r.stop, static.stop), stop))
            if g.stop - g.start > static.stop - static.start:
                return g, (f"static capture: the still, settled stretch around the static step, "
                           f"{(g.stop - g.start) / fs:.1f} s ({(static.stop - static.start) / fs:.1f} s in the step)")
            break
    return static, None


def _grow_rests(det: RestDetector, span: slice, static: slice | None, tracks: list, noise: NoiseFloor,
                min_rest_s: float, fs: float, track_rest_s: float = 3.0, min_static_s: float = 10.0,
                grow_static: bool = True) -> slice | None:
    """The tracks' rests grown, as a bare dump's (:func:`auto`), over the still stretch each lies in:
    a stretch shared by the end of one track and the start of the next is split in halves, the last
    track's end rest is the first ``track_rest_s`` of its stretch (at least its own), and the first
    track's start rest is the last ``track_rest_s`` of the static capture's stretch (the static
    capture then ends there; with ``grow_static`` it runs up to there). Only the
    outer edges move (a rest's edge at its motion stays), so the integration windows do not
    change. Returns the static capture (shortened when its tail became the first rest); the
    tracks are changed in place."""
    still = det.rests(span, noise=noise, min_rest_s=min_rest_s)
    if not still:
        return static
    ends = [(t.rest_after.start, k, "a") for k, t in enumerate(tracks) if t.rest_after is not None]
    starts = [(t.rest_before.stop - 1, k, "b") for k, t in enumerate(tracks) if t.rest_before is not None]
    where = {}
    for pos, k, side in ends + starts:
        i = next((i for i, r in enumerate(still) if r.start <= pos < r.stop), None)
        if i is not None:
            where.setdefault(i, []).append((pos, k, side))
    rl = int(round(track_rest_s * fs))
    for i, mem in where.items():
        S = still[i]
        mem.sort()
        sides = [m[2] for m in mem]
        if sides == ["a", "b"]:
            (_, ka, _), (_, kb, _) = mem
            ra, rb = tracks[ka].rest_after, tracks[kb].rest_before
            mid = (S.start + S.stop) // 2
            if ra.start < mid < rb.stop:
                tracks[ka].rest_after = slice(ra.start, mid)
                tracks[kb].rest_before = slice(mid, rb.stop)
        elif sides == ["a"]:  # the last track's end rest: as auto, its first track_rest_s of the stretch
            ra = tracks[mem[0][1]].rest_after
            tracks[mem[0][1]].rest_after = slice(ra.start, max(ra.stop, min(S.stop, ra.start + rl)))
        elif sides == ["b"]:
            t = tracks[mem[0][1]]
            rb = t.rest_before
            if static is not None and S.start <= static.start < S.stop:
                # the static capture's stretch: its last track_rest_s start the track (as auto does);
                # a grown static capture then runs up to them, however long the track's own rest
                if rb.stop - rl - static.start >= int(round(min_static_s * fs)) and (grow_static or rb.stop - rl < rb.start):
                    t.rest_before = slice(rb.stop - rl, rb.stop)
                    static = slice(static.start, rb.stop - rl if grow_static else min(static.stop, rb.stop - rl))
            elif static is None or static.stop <= S.start:
                t.rest_before = slice(min(rb.start, S.start), rb.stop)
    return static


def _static_from_steps(det: RestDetector, steps: list, statics: list, settled: slice | None, n: int,
                       min_rest_s: float, fs: float, notes: list, warnings: list) -> tuple:
    """(static capture, noise floors) of :func:`from_steps`: the last static step's longest still
    stretch (floors from the step itself), grown over the settled region when there is one
    (:func:`_grow_static`); the floors from the quietest windows without one. Appends to
    ``notes`` / ``warnings``."""
    static = None
    noise = None
    if statics:
        ssl = _step_slice(statics[-1], n)
        if ssl.stop - ssl.start > 0:
            if len(statics) > 1:
                notes.append(f"{len(statics)} static steps; using the last ({statics[-1]['step']})")
            # floors from the step itself, then its longest still stretch
            rs = det.rests(ssl, noise=det.noise(ssl), min_rest_s=min_rest_s)
            if rs:
                static = max(rs, key=lambda r: r.stop - r.start)
                if (static.stop - static.start) < 0.8 * (ssl.stop - ssl.start):
                    warnings.append(f"static step {statics[-1]['step']}: only {(static.stop - static.start) / fs:.1f} s "
                                    f"of {(ssl.stop - ssl.start) / fs:.1f} s still; using that")
                noise = det.noise(static)
                if settled is not None:
                    static, note = _grow_static(det, static, settled, steps, ssl, noise, min_rest_s, fs)
                    if note:
                        notes.append(note)
                    noise = det.noise(static)
    if noise is None:
        noise = det.noise(None)
    return static, noise


def _tracks_from_steps(det: RestDetector, steps: list, n: int, noise, min_rest_s: float, fs: float,
                       split_tracks: bool) -> tuple:
    """(tracks, other still steps [(name, rest)], every rest detected) of :func:`from_steps`: a track
    per ``track`` step (from its first rest to its last), a track per motion between consecutive
    rests of a ``poses`` step (and of a track step with ``split_tracks``), the longest rest of an
    ``attitude`` / ``rest`` step."""
    tracks, extra, all_rests = [], [], []
    for st in steps:
        kind = st.get("kind")
        sl = _step_slice(st, n)
        if sl.stop <= sl.start:
            continue
        n0 = len(tracks)
        if kind == "poses" or (kind == "track" and split_tracks):
            rs = det.rests(sl, noise=noise, min_rest_s=min_rest_s)
            all_rests += rs
            name = str(st.get("step", f"poses{len(tracks) + 1}"))
            if len(rs) < 2:
                tracks.append(_split_track(name, sl, rs, fs))
            else:
                tracks += _tracks_between(rs, name)
        elif kind == "track":
            rs = det.rests(sl, noise=noise, min_rest_s=min_rest_s)
            all_rests += rs
            tracks.append(_split_track(str(st.get("step", f"track{len(tracks) + 1}")), sl, rs, fs))
        elif kind in ("attitude", "rest"):
            rs = det.rests(sl, noise=noise, min_rest_s=min_rest_s)
            all_rests += rs
            if rs:
                extra.append((str(st.get("step", kind)), max(rs, key=lambda r: r.stop - r.start)))
        for t in tracks[n0:]:
            t.kept_gravity_only = kept_gravity_only_by(st)
    return tracks, extra, all_rests


def kept_gravity_only_by(step: dict) -> str | None:
    """Who kept a track step gravity-only in the session at a magnetic disturbance (its
    ``step_end``'s ``gravity_only`` and ``kept_by``): "the operator", "the --auto session" (nobody
    to move the magnet), "the session" (a capture that does not say); None: nobody."""
    if not step.get("gravity_only"):
        return None
    return {"operator": "the operator", "auto": "the --auto session"}.get(step.get("kept_by"), "the session")


def _kept_gravity_only_notes(tracks: list) -> list:
    """One note per chooser: the tracks kept gravity-only in the session, gravity only in the fit."""
    by: dict = {}
    for t in tracks:
        if t.kept_gravity_only:
            by.setdefault(t.kept_gravity_only, []).append(t.name)
    return [f"{', '.join(names)} kept gravity-only by {who} at a magnetic disturbance: gravity only in the fit "
            f"and out of the magnetometer's self-calibration, whatever its own field check says"
            for who, names in by.items()]


def _used_temperature_c(det: RestDetector, static: slice | None, tracks: list) -> float:
    """Median temperature over the samples the fit uses (the static capture and the tracks' rests),
    over the detector's whole view when there are none."""
    used = [static] + [x for t in tracks for x in (t.rest_before, t.rest_after) if x is not None]
    used = [u for u in used if u is not None]
    off, sub = det.s0, det.sub
    if used:
        idx = np.concatenate([np.arange(u.start - off, u.stop - off) for u in used])
        temp = float(np.median(sub.temp_c[idx]))
    else:
        temp = float(np.median(sub.temp_c))
    return temp


def from_steps(batch: SampleBatch, steps: list[dict], target_temp_c: float = TARGET_TEMP_C, *,
               temp_tol_c: float = 0.5, min_tracks: int = 1, window_s: float = 0.2,
               min_rest_s: float = 0.5, split_tracks: bool = False, extend_static: bool = True,
               max_slope_c_per_s: float = 0.01, extend_rests: bool = True) -> Segments:
    """Segments of a session from its steps (kinds warmup|static|attitude|track|poses|rest).

    A ``poses`` step (a many-pose sequence: rest, motion, rest, motion, ... rest) gives one track
    per motion between two consecutive rests inside it, named ``STEP.1``, ``STEP.2``, ...;
    ``split_tracks=True`` treats every ``track`` step so too (by default a track step is one
    track from its first rest to its last, as in the paper).

    The static capture is the static step's longest still stretch, grown (``extend_static``) over
    the whole still stretch it lies in, as far as the temperature is settled at the target (the
    rule of :func:`auto`) and up to the first track: the settled tail of the warm-up and the
    attitude step are still data at the target temperature too, and more of them is a better bias.
    A bare dump of the same session so gets the same static capture as its events do.
    ``extend_rests``: the tracks' rests grown over their still stretches the way :func:`auto` cuts
    them (:func:`_grow_rests`): the same rests, so the same reference attitudes, means and
    magnetometer calibration, as the bare dump's."""
    n = len(batch)
    if n == 0:
        raise BenchtoolError("the capture holds no samples")
    fs = sample_rate_hz(batch)
    notes, warnings = [], []
    statics = [s for s in steps if s.get("kind") == "static"]
    warm = [s for s in steps if s.get("kind") == "warmup"]
    warmup_end = max([int(s["end"]) for s in warm], default=0)
    used_steps = [s for s in steps if s.get("kind") in ("static", "track", "poses", "attitude", "rest")]
    span = slice(min([int(s["start"]) for s in used_steps], default=0), max([int(s["end"]) for s in used_steps], default=n))
    span = slice(min(max(span.start, 0), n), min(span.stop, n))  # steps past the data (a truncated raw.bin)
    # the settled region (the same rule as a bare dump's, :func:`auto`): the static capture grows over
    # the still, settled data around its step (the warm-up's settled tail, the attitude step)
    settled = None
    tgt = effective_target(batch, target_temp_c)
    if extend_static and statics and tgt is not None:
        try:
            s0, e0, _ = _settled_region(batch, fs, tgt, temp_tol_c, max_slope_c_per_s, [], [])
        except BenchtoolError:
            s0 = e0 = None
        ssl0 = _step_slice(statics[-1], n)
        if s0 is not None and s0 < ssl0.stop and e0 > ssl0.start:
            settled = slice(int(s0), int(e0))
            span = slice(min(span.start, settled.start), span.stop)
    det = RestDetector(batch, window_s, fs, span)
    static, noise = _static_from_steps(det, steps, statics, settled, n, min_rest_s, fs, notes, warnings)
    tracks, extra, all_rests = _tracks_from_steps(det, steps, n, noise, min_rest_s, fs, split_tracks)
    notes += _kept_gravity_only_notes(tracks)
    if extend_rests and tracks:
        static = _grow_rests(det, span, static, tracks, noise, min_rest_s, fs, grow_static=settled is not None)
    if static is not None:  # a still step the grown static capture took in serves once
        extra = [(nm, r) for nm, r in extra if r.stop <= static.start or r.start >= static.stop]
    off, sub = det.s0, det.sub
    temp = _used_temperature_c(det, static, tracks)
    target_temp_c = effective_target(batch, target_temp_c)
    if target_temp_c is not None and abs(temp - target_temp_c) > temp_tol_c:
        off_c = temp - target_temp_c  # (not `off`: that is the view's first index, below)
        warnings.append(f"data taken at {temp:.2f} °C, not at the target {target_temp_c:.1f} ± {temp_tol_c:.1f} °C "
                        f"({abs(off_c):.2f} °C {'short of' if off_c < 0 else 'above'} it)")
    seg = Segments(static, tracks, temp, warmup_end, extra, sorted(all_rests + ([static] if static else []),
                   key=lambda r: r.start), fs, noise, notes, warnings, (batch, off, sub))
    return seg.require(min_tracks) if min_tracks > 0 else seg


# --- automatic (bare dump) -----------------------------------------------------------------------


def _settled_region(batch, fs: float, target_c: float, tol_c: float, max_slope: float, notes: list,
                    warnings: list) -> tuple[int, int, float]:
    """(start, stop, temperature) of the samples a bare dump's fit uses: the longest settled region
    of :func:`batch_temperature_state` (momentary excursions inside it kept, with a note), or for a
    heater that never reaches the target the longest flat stretch, with a warning saying how far
    off the target it is."""
    st = batch_temperature_state(batch, target_c, tol_c, max_slope, fs)
    n = len(batch)
    if not st.regions:
        raise BenchtoolError("the temperature never settles (no stretch with a slope below "
                             f"{max_slope:g} °C/s): no static data for the bias")
    k = max(range(len(st.regions)), key=lambda i: st.t_s[st.regions[i][1] - 1] - st.t_s[st.regions[i][0]])
    a, b = st.regions[k]
    temp = st.region_temperature_c(k)
    q = st.q
    s0, e0 = a * q, (n if b >= len(st.settled) else b * q)
    out = (~st.settled[a:b]).sum() * q / fs
    if out > 0:
        notes.append(f"temperature off its settled level for {out:.1f} s inside the used data (momentary: kept)")
    if st.stalled:
        off = temp - target_c
        warnings.append(f"the data never reach the target temperature {target_c:.1f} ± {tol_c:.1f} °C: the "
                        f"heater settled at {temp:.2f} °C, {abs(off):.2f} °C {'short of' if off < 0 else 'above'} "
                        f"the target; using that stretch (the profile is for {temp:.2f} °C)")
    return int(s0), int(e0), temp



def auto(batch: SampleBatch, target_temp_c: float = TARGET_TEMP_C, temp_tol_c: float = 0.5, *,
         min_tracks: int = 1, min_static_s: float = 10.0, window_s: float = 0.2, min_rest_s: float = 1.0,
         max_slope_c_per_s: float = 0.01, track_rest_s: float = 3.0) -> Segments:
    """Segments of a bare dump (no events): skip the warm-up, static capture, then tracks.

    ``target_temp_c=None``: no temperature gating (a recording without a heater or without a
    temperature): the whole batch is used; so too for an imported recording or one without any
    temperature (:func:`effective_target`).

    The static capture is the first still interval of at least ``min_static_s`` at the target
    temperature; if a track starts right after it, its last ``track_rest_s`` serve as that track's
    rest (and are not part of the static capture). Consecutive rests after it bound the tracks; a
    rest between two tracks is split in halves.

    Only still stretches of at least ``min_rest_s`` (1 s: the procedure's ``tracks.min_rest_s``, the
    shortest rest a guided session accepts at a track's end) bound tracks: a shorter pause of the
    hand inside a motion stays part of that motion, as it does in the session's own track step."""
    n = len(batch)
    if n == 0:
        raise BenchtoolError("the capture holds no samples")
    fs = sample_rate_hz(batch)
    notes, warnings = [], []
    target_temp_c = effective_target(batch, target_temp_c)
    if target_temp_c is None:
        # no heater, no target (an imported recording): every sample is usable
        s0, e0 = 0, n
        T = np.asarray(batch.temp_c, float)
        temp = float(np.nanmedian(T)) if np.isfinite(T).any() else float("nan")
    else:
        s0, e0, temp = _settled_region(batch, fs, target_temp_c, temp_tol_c, max_slope_c_per_s, notes, warnings)
    warmup_end = int(s0)
    if s0 > 0:
        notes.append(f"first {s0 / fs:.1f} s skipped (warming up to {temp:.1f} °C)")
    where = f"at {temp:.1f} °C" if target_temp_c is not None else "in the recording"
    region = slice(s0, e0)
    det = RestDetector(batch, window_s, fs, region)
    rests = det.rests(region, noise=det.noise(None), min_rest_s=min_rest_s)
    statics = [r for r in rests if r.stop - r.start >= min_static_s * fs]
    if not statics:
        raise BenchtoolError(f"no static capture: no still stretch of at least {min_static_s:g} s {where}")
    # second pass with the floors of the first long still interval
    noise = det.noise(statics[0])
    rests = det.rests(region, noise=noise, min_rest_s=min_rest_s)
    k0 = next((i for i, r in enumerate(rests) if r.stop - r.start >= min_static_s * fs), None)
    if k0 is None:
        raise BenchtoolError(f"no static capture: no still stretch of at least {min_static_s:g} s {where}")
    first, later = rests[k0], rests[k0 + 1:]
    rl = int(round(track_rest_s * fs))
    if later and first.stop - first.start >= rl + int(round(min_static_s * fs)):
        static = slice(first.start, first.stop - rl)
        bounds = [slice(first.stop - rl, first.stop)] + later  # its tail starts the first track
    else:
        static = first
        bounds = later
        if later:
            notes.append("static capture too short to lend its end to a track: the first track starts "
                         "at the next rest")
    # a rest between two tracks is split in halves: the end of one, the start of the next
    tracks = _tracks_between(bounds, "track", sep="")
    if tracks:  # the last track's end rest: its first track_rest_s, as the first one's start rest is
        # the static capture's last (the still stretch after a guided session's last track runs on
        # while its fit and save do: the session's own fit never saw it)
        t = tracks[-1]
        t.rest_after = slice(t.rest_after.start, min(t.rest_after.stop, t.rest_after.start + rl))
        t.span = slice(t.span.start, t.rest_after.stop)
    if e0 < n:
        notes.append(f"data after {e0 / fs:.1f} s not used (temperature not settled at the target)")
    all_rests = rests[k0:]
    seg = Segments(static, tracks, temp, warmup_end, [], all_rests, fs, noise, notes, warnings, (batch, det.s0, det.sub))
    return seg.require(min_tracks) if min_tracks > 0 else seg
