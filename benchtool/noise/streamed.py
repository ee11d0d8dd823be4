"""Streamed analysis: Allan deviation and noise report in bounded memory, captures of any length."""

from __future__ import annotations

import math
import os

import numpy as np

from .. import BenchtoolError
from .dot import _dot
from .edf import NOISE_ID_MIN_POINTS, ONE_SIGMA_CI, noise_id_lag1
from .allan import AllanDeviation, BLOCK, _settle_alpha, _with_intervals, octave_m
from .readoff import AxisNoise, bias_instability, random_walk, white_noise
from .report import AXES, _assemble, _timing_warnings
from .spill import SPILL_CHUNK, Spill, _part_checks, _spill_hist, spill_capture, static_range


# --- streamed analysis (bounded memory, captures of any length) ----------------------------------
#
# A day at 819.2 Hz is 70.8 M samples: float64 copies of six channels would be 3.4 GB. The streamed
# path decodes the capture once, in chunks, into a spill of the wire's own integers (a temporary
# file per channel: gyro and accel LSB as int16, temperature int16, flags, timestamp steps int32),
# then computes everything from those files with a fixed amount of memory:
#
# - the phase is the running sum of the integer LSB, kept per axis in a temporary file as int32
#   modulo 2^32 (:class:`_Phase`) with its exact int64 value every 2^15 samples; the second
#   differences x[i+2m] - 2x[i+m] + x[i] are exact integers (the mean removal of the in-memory
#   path cancels out of them exactly), taken in int32 from that file at the three offsets i, i+m,
#   i+2m in chunks: exact wherever they are below 2^31 in magnitude, which a bound from the
#   samples' range and the checkpoints guarantees per factor (else that factor is taken from the
#   restored int64 phase); so the overlapping ADEV at every tau is the in-memory one's (to
#   rounding), at half the bytes of a float64 phase;
# - the noise type per tau (lag-1 autocorrelation of the block means) from exact running sums
#   (:class:`_Lag1`) where there are too many block means to hold, else from the block means
#   themselves with the same functions as in memory;
# - mean and sigma from integer sums; tau0 from an exact histogram of the timestamp steps.

SPILL_NEAR = 1 << 17  # offsets up to 2 x this come from one read of the base window
PHASE_DTYPE = np.int32  # the phase file's integers: the running sum modulo 2^32
PHASE_CK = 1 << 15  # the exact phase kept every this many samples (restores any wrapped value)
Z_HOLD_MAX = 1 << 16  # block means held (and identified as in memory) up to this many


class _SeqStats:
    """Running sums of one series (shifted by its first value against cancellation) for the lag-1
    autocorrelation: n, sum, sum of squares, sum of lag-1 products, first and last."""

    def __init__(self) -> None:
        self.n = 0
        self.ref = 0.0
        self.s = self.q = self.p = 0.0
        self.first = self.last = 0.0

    def add(self, v: np.ndarray) -> None:
        if not v.size:
            return
        if self.n == 0:
            self.ref = float(v[0])
        w = v - self.ref
        self.s += float(w.sum())
        self.q += _dot(w, w)
        self.p += _dot(w[:-1], w[1:]) + (self.last * float(w[0]) if self.n else 0.0)
        if self.n == 0:
            self.first = float(w[0])
        self.last = float(w[-1])
        self.n += int(v.size)

    def r1(self) -> float | None:
        n = self.n
        if n < 2:
            return None
        mu = self.s / n
        den = self.q - n * mu * mu
        if not den > 0:
            return None
        num = self.p - mu * (self.s - self.last) - mu * (self.s - self.first) + (n - 1) * mu * mu
        return num / den


class _Lag1:
    """:func:`noise_id_lag1` (rate data, dmax 2) of a series fed in pieces: the series and (with
    ``levels`` 3) its first and second differences as running sums. With fewer levels,
    :meth:`alpha` returns :attr:`MORE` where it would need a difference it has not summed."""

    MORE = object()

    def __init__(self, levels: int = 3) -> None:
        self.levels = [_SeqStats() for _ in range(levels)]
        self._tail = [None, None]  # last value of levels 0 and 1

    def add(self, z: np.ndarray) -> None:
        z = np.asarray(z, np.float64)
        top = len(self.levels) - 1
        for d in range(top + 1):
            if not z.size:
                return
            self.levels[d].add(z)
            if d == top:
                return
            prev = self._tail[d]
            self._tail[d] = float(z[-1])
            z = np.diff(z) if prev is None else np.diff(np.concatenate(([prev], z)))

    def alpha(self):
        if self.levels[0].n < NOISE_ID_MIN_POINTS:
            return None
        d = 0
        while True:
            if d >= len(self.levels):
                return self.MORE
            r1 = self.levels[d].r1()
            if r1 is None:
                return None
            delta = r1 / (1.0 + r1)
            if delta < 0.25 or d >= 2:
                return int(-round(2.0 * delta) - 2 * d)
            d += 1


class _Phase:
    """The phase (running sum) of channel ``k`` of a spill's samples ``i0..i0+n``: ``x[j]`` for
    ``j = 0..n`` (``x[0] = 0``), exact integers, in a temporary file as :data:`PHASE_DTYPE`
    (int32: the running sum modulo 2^32, half the bytes of float64 to write, read and stream
    through the cache), with the exact int64 value every :data:`PHASE_CK` samples
    (``ck``) to restore any value from its wrapped one. Written in one pass over the spill, which
    also gives the sums for the mean and sigma (``s1``, ``s2``: exact integers) and the range of
    the samples (``ymin``, ``ymax``) that bounds every difference the ADEV passes take.

    Differences of wrapped values taken in the same integer type are the true differences
    modulo 2^32: exact wherever the true difference is below 2^31 in magnitude, which
    :meth:`d2_bound` guarantees for a factor's second differences (else the pass restores the
    exact values with :meth:`exact` for that factor)."""

    def __init__(self, spill: Spill, k: str, i0: int, n: int) -> None:
        import tempfile

        self.n = int(n)
        self.dt = np.dtype(PHASE_DTYPE)
        self.lim = 1 << (8 * self.dt.itemsize - 1)  # |true difference| below this: exact
        self.K = K = int(PHASE_CK)
        self.file = tempfile.TemporaryFile(dir=spill.tmpdir)
        self.file.write(np.zeros(1, self.dt).tobytes())
        C = SPILL_CHUNK
        c64, cw, yf = np.empty(C, np.int64), np.empty(C, self.dt), np.empty(C)
        ck = [np.zeros(1, np.int64)]
        run = s2 = 0
        lo, hi = 0, 0
        r = 0  # samples done: this chunk's phase values are x[r + 1 .. r + L]
        for _, y in spill.iter_chunks(k, int(i0), int(i0) + self.n, C):
            L = y.shape[0]
            c = c64[:L]
            np.cumsum(y, dtype=np.int64, out=c)
            c += run
            ck.append(c[(-(r + 1)) % K::K].copy())  # x at the multiples of K in this chunk
            w = cw[:L]
            np.copyto(w, c, casting="unsafe")  # modulo 2^bits
            self.file.write(w)
            f = yf[:L]
            f[:] = y
            s2 += int(_dot(f, f))  # exact: a chunk's sum of squares is below 2^53
            ylo, yhi = int(y.min()), int(y.max())
            lo, hi = (ylo, yhi) if r == 0 else (min(lo, ylo), max(hi, yhi))
            run = int(c[-1])
            r += L
        self.file.flush()
        self.s1, self.s2 = run, s2
        self.ck = np.concatenate(ck)
        self.ymin, self.ymax = lo, hi
        self.amax = max(abs(lo), abs(hi))
        if (K - 1) * self.amax >= self.lim:  # a phase value restored from the checkpoint before it
            raise RuntimeError(f"phase checkpoints every {K} samples are too far apart for {self.dt}")
        self._xs = None

    def read(self, j0: int, out: np.ndarray) -> np.ndarray:
        """Wrapped ``x[j0 : j0 + len(out)]`` (clipped to the phase) read into ``out``: the filled part."""
        j0 = int(j0)
        cnt = min(out.shape[0], self.n + 1 - j0)
        if cnt <= 0 or j0 < 0:
            return out[:0]
        v = out[:cnt]
        size = self.dt.itemsize
        mv = memoryview(v).cast("B")
        got = 0
        while got < cnt * size:  # pread: no shared file position, so the axes can run in threads
            k = os.preadv(self.file.fileno(), [mv[got:]], j0 * size + got)
            if k <= 0:
                raise OSError("short read of a temporary phase file")
            got += k
        return v

    def exact_at(self, j: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The exact (int64) phase at positions ``j`` from its wrapped values ``v`` there."""
        base = self.ck[np.asarray(j, np.int64) // self.K]
        return base + (v - base.astype(self.dt)).astype(np.int64)

    def exact(self, j0: int, v: np.ndarray) -> np.ndarray:
        """The exact (int64) phase ``x[j0 : j0 + len(v)]`` from its wrapped values ``v``."""
        return self.exact_at(np.arange(int(j0), int(j0) + v.shape[0], dtype=np.int64), v)

    def d2_bound(self, m: int) -> int:
        """An upper bound of ``|x[j + 2m] - 2 x[j + m] + x[j]|`` over all ``j`` (exact integers).

        At once ``m (ymax - ymin)``; where that is not below the wrap limit, from the
        checkpoints: with ``c`` the middle of the samples' range and ``R`` the largest
        ``|y - c|``, the second difference of ``x'[j] = x[j] - c j`` is the same, and
        ``S[j] = x'[j + m] - x'[j]`` lies within ``2 K R`` of a difference of checkpoints
        ``q = m // K`` or ``q + 1`` apart, so ``|d| <= max S - min S`` is bounded by the range of
        those differences plus ``4 K R``."""
        m = int(m)
        simple = m * (self.ymax - self.ymin)
        if simple < self.lim:
            return simple
        K = self.K
        c = (self.ymin + self.ymax) // 2
        R = max(self.ymax - c, c - self.ymin)
        if self._xs is None:
            self._xs = self.ck - c * K * np.arange(self.ck.shape[0], dtype=np.int64)
        xs = self._xs
        lo = hi = None
        for q in (m // K, m // K + 1):
            if q >= xs.shape[0]:
                continue
            d = xs[q:] - xs[:xs.shape[0] - q]
            dl, dh = int(d.min()), int(d.max())
            lo, hi = (dl, dh) if lo is None else (min(lo, dl), max(hi, dh))
        if lo is None:
            return simple
        return min(simple, hi - lo + 4 * K * R)

    def close(self) -> None:
        self.file.close()


def _block_sums(ph: _Phase, a: int, base: np.ndarray, L: int, m: int, carry, exact: bool):
    """The sums of the samples over the blocks of ``m`` that end at the multiples of ``m`` inside
    ``x[a .. a + L)`` (``base`` holds the wrapped ``x[a ..]``), as float64, and the new carry (the
    phase at the last multiple). ``exact``: from the restored exact phase (blocks whose sum may
    reach the wrap limit), else by wrapped differences. ``(None, carry)`` when there is none."""
    first = -(-a // m) * m
    if first >= a + L:
        return None, carry
    v = base[first - a: L: m]
    if exact:
        v = ph.exact_at(np.arange(first, a + L, m, dtype=np.int64), v)
    z = np.diff(v) if carry is None else np.diff(np.concatenate(([carry], v)))
    return z.astype(np.float64), v[-1]


def _lag_pass(ph: _Phase, ms: list, carry_levels: int) -> list:
    """:class:`_Lag1` (``carry_levels`` differencing levels) of the block means at each factor
    in ``ms``, from one sequential read of the phase."""
    lags = [_Lag1(carry_levels) for _ in ms]
    carry = [None] * len(ms)
    exact = [m * ph.amax >= ph.lim for m in ms]
    C = SPILL_CHUNK
    buf = np.empty(C, ph.dt)
    for a in range(0, ph.n + 1, C):
        base = ph.read(a, buf)
        for i, m in enumerate(ms):
            z, carry[i] = _block_sums(ph, a, base, base.shape[0], m, carry[i], exact[i])
            if z is not None:
                lags[i].add(z)
    return lags


def _allan_streamed(ph: _Phase, tau0_s: float, ms, scale: float, ci: float = ONE_SIGMA_CI) -> AllanDeviation:
    """:func:`allan_deviation` (overlapping, rate data, noise type identified per tau) of the
    series whose phase ``ph`` reads, at averaging factors ``ms``, in the unit ``scale`` x LSB.

    One pass over the phase: a base window (offsets up to ``2 SPILL_NEAR``) and one window per
    farther offset (m and 2m) per chunk; the second differences in L2-sized blocks. The noise
    type of the factors with too many block means to hold comes from running lag-1 sums of the
    block means themselves in that pass; the sums of their first and second differences, needed
    only where the block means are not white-like (lag-1 delta >= 0.25), in a second pass for
    those factors alone."""
    n = ph.n
    n_phase = n + 1
    ms = np.asarray(ms, np.int64)
    ms = ms[(ms >= 1) & (n_phase - 2 * ms >= 1)]
    K = ms.shape[0]
    nterm = np.maximum(n_phase - 2 * ms, 0)
    hold = [(n // int(m) + 1) <= Z_HOLD_MAX for m in ms.tolist()]
    sums, zs, lag = _d2_pass(ph, ms, nterm, hold)
    more = [i for i in range(K) if lag[i] is not None and lag[i].alpha() is _Lag1.MORE]
    if more:
        for i, lg in zip(more, _lag_pass(ph, [int(ms[i]) for i in more], 3)):
            lag[i] = lg
    dev = np.full(K, np.nan)
    alph = np.zeros(K, np.int64)
    last_alpha = 0
    for i, m in enumerate(ms.tolist()):
        k = int(nterm[i])
        dev[i] = math.sqrt(sums[i] / (2.0 * k)) / m * scale if k else np.nan
        if hold[i]:
            z = (np.concatenate(zs[i]) if zs[i] else np.zeros(0)) / m * scale
            a = noise_id_lag1(z, "rate")
            nz = z.shape[0]
        else:
            z = None
            a = lag[i].alpha()
            nz = lag[i].levels[0].n
        last_alpha = alph[i] = _settle_alpha(a, z, nz, last_alpha)
    return _with_intervals(ms, dev, nterm.astype(np.int64), alph, tau0_s, n_phase, True, ci)


def _d2_pass(ph: _Phase, ms: np.ndarray, nterm: np.ndarray, hold: list) -> tuple:
    """The one pass of :func:`_allan_streamed` over the phase: per factor, the sum of squared
    second differences, the block sums of the samples at that factor (``hold``: held) or the
    running lag-1 sums of them (:class:`_Lag1`, one level). Returns ``(sums, held block sums,
    lag sums)``.

    The second differences are taken in the phase's wrapped integers (exact: :meth:`_Phase.d2_bound`
    below the wrap limit), then squared and summed in float64 by short BLAS dots; a factor whose
    bound reaches the limit takes them from the restored exact phase instead (same integers,
    same blocks: the same sum, slower)."""
    n_phase = ph.n + 1
    K = ms.shape[0]
    mlist = ms.tolist()
    sums = np.zeros(K)
    zs = [[] for _ in range(K)]  # block sums (held)
    lag = [None if hold[i] else _Lag1(1) for i in range(K)]
    carry = [None] * K  # last phase value at a multiple of m
    fast = [ph.d2_bound(m) < ph.lim for m in mlist]
    exact_z = [m * ph.amax >= ph.lim for m in mlist]
    near = max([int(2 * m) for m in mlist if 2 * m <= 2 * SPILL_NEAR], default=0)
    far = sorted({int(o) for m in mlist for o in (m, 2 * m) if o > near and o < n_phase})
    C = SPILL_CHUNK
    dt = ph.dt
    base_buf = np.empty(C + near, dt)
    far_buf = {o: np.empty(C, dt) for o in far}
    buf = np.empty(BLOCK, dt)
    fbuf = np.empty(BLOCK)
    small_m = min(BLOCK // 8, near // 2)  # factors whose second differences come from D (below)
    dbuf = np.empty(BLOCK + small_m, dt)
    base = ph.read(0, base_buf)
    for a in range(0, n_phase, C):
        L = min(C, n_phase - a)
        if a:
            kept = max(0, base.shape[0] - C)
            base_buf[:kept] = base[C:]
            base = base_buf[:kept + ph.read(a + kept, base_buf[kept:]).shape[0]]
        cache = {o: ph.read(a + o, far_buf[o]) for o in far if a + o < n_phase}

        def src(o: int) -> np.ndarray:
            return base[o:] if o <= near else cache[o]

        cnts = [min(L, int(nterm[i]) - a) for i in range(K)]
        # block by block, every factor in turn: the block's base stays in L2 for all of them
        for p in range(0, max(cnts, default=0), BLOCK):
            for i, m in enumerate(mlist):
                q = min(cnts[i], p + BLOCK)
                if q <= p or not fast[i]:
                    continue
                bb = buf[: q - p]
                if m <= small_m:
                    # d = D[j + m] - D[j] with D[j] = x[j + m] - x[j]: two passes instead of three
                    dd = dbuf[: q - p + m]
                    np.subtract(base[p + m: q + 2 * m], base[p: q + m], out=dd)
                    np.subtract(dd[m:], dd[:-m], out=bb)
                else:
                    x1, x2 = src(m), src(2 * m)
                    np.subtract(x2[p:q], x1[p:q], out=bb)
                    bb -= x1[p:q]
                    bb += base[p:q]
                f = fbuf[: q - p]
                f[:] = bb
                sums[i] += _dot(f, f)
        for i, m in enumerate(mlist):
            if not fast[i] and cnts[i] > 0:
                c = cnts[i]
                x0 = ph.exact(a, base[:c])
                x1 = ph.exact(a + m, src(m)[:c])
                x2 = ph.exact(a + 2 * m, src(2 * m)[:c])
                d = (x2 - x1 - x1 + x0).astype(np.float64)
                for p in range(0, c, BLOCK):
                    sums[i] += _dot(d[p:p + BLOCK], d[p:p + BLOCK])
            # the block sums at this factor inside this chunk, for the noise type
            z, carry[i] = _block_sums(ph, a, base, L, m, carry[i], exact_z[i])
            if z is not None:
                if hold[i]:
                    zs[i].append(z)
                else:
                    lag[i].add(z)
    return sums, zs, lag


def axis_noise_streamed(spill: Spill, k: str, i0: int, i1: int, tau0_s: float, scale: float, *,
                        ci: float = ONE_SIGMA_CI) -> AxisNoise:
    """:func:`axis_noise` of channel ``k`` (samples ``i0..i1``) of a spill, in bounded memory."""
    n = int(i1 - i0)
    ph = _Phase(spill, k, i0, n)
    try:
        ad = _allan_streamed(ph, tau0_s, octave_m(n + 1, True), scale, ci)
        if len(ad) == 0:
            raise BenchtoolError(f"record too short for an Allan deviation ({n} samples)")
        wn = white_noise(ad)
        bi = bias_instability(ad, fine=lambda grid: _allan_streamed(ph, tau0_s, grid, scale, ci))
        rw = random_walk(ad, bi)
    finally:
        ph.close()
    s1, s2 = ph.s1, ph.s2
    mean = s1 / n * scale
    sigma = math.sqrt(max(n * s2 - s1 * s1, 0) / (n * (n - 1))) * scale if n > 1 else float("nan")
    return AxisNoise(n, float(n * tau0_s), 1.0 / tau0_s, float(mean), float(sigma), ad, wn, bi, rw)


def analysis_threads() -> int:
    """Threads for the per-axis analysis: the cores this process may run on (at most the 6
    axes); ``BENCHTOOL_THREADS`` overrides (1: everything on the calling thread)."""
    from ..stream import _cores

    return max(1, min(6, _cores()))


def noise_report_streamed(cap, *, source: str = "", warnings: list | None = None, tmpdir=None) -> dict:
    """:func:`noise_report` of :func:`static_part` of a wire capture, in memory independent of its
    length (see the streamed-analysis notes above): same figures to rounding."""
    sp, sd = spill_capture(cap, tmpdir)
    with sp:
        return noise_report_spill(cap, sp, sd.stats, sd.info if sd.infos else None, source=source, warnings=warnings)


def noise_report_spill(cap, sp: Spill, stats, info, *, source: str = "", warnings: list | None = None) -> dict:
    """:func:`noise_report_streamed` of a capture already spilled (``sp``; ``stats``: its
    DecodeStats, ``info`` its first INFO frame's DeviceInfo or None): ``benchtool report`` on a
    long capture spills it once for its noise and its whole-session figures."""
    from .. import stream

    i0, i1, where, warns = static_range(cap, sp)
    if i1 - i0 < 2:
        raise BenchtoolError(f"the static part ({where}) is empty")
    _part_checks(cap, sp, stats, i0, i1, warns)
    warns = list(warnings or []) + warns
    n = i1 - i0
    if n < 64:
        raise BenchtoolError(f"the static part has {n} samples: too short for noise analysis (needs >= 64)")
    vals, cnts = _spill_hist(sp, i0, i1)
    tau0 = _timing_warnings(n, vals, cnts, warns)
    g, a = {}, {}
    chans = [("g", ax, "g" + ax, sp.gyro_dps_per_lsb) for ax in AXES] + \
            [("a", ax, "a" + ax, sp.sensor.accel_g_per_lsb) for ax in AXES]
    with stream.progress(len(chans), "Allan deviation", unit="axes") as bar:
        # the six axes are independent and numpy / BLAS / pread release the GIL: one thread
        # per core (each holds its own ~20 MB of windows; the spill is read with pread)
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=analysis_threads()) as ex:
            futs = [(kind, ax, ex.submit(axis_noise_streamed, sp, k, i0, i1, tau0, scale))
                    for kind, ax, k, scale in chans]
            for kind, ax, fut in futs:
                (g if kind == "g" else a)[ax] = fut.result()
                bar.advance(1)
    ts = tmin = tmax = None
    s = 0
    for _, t in sp.iter_chunks("temp", i0, i1):
        s += int(t.sum(dtype=np.int64))
        lo, hi = int(t.min()), int(t.max())
        tmin = lo if tmin is None else min(tmin, lo)
        tmax = hi if tmax is None else max(tmax, hi)
    ts = s / n
    c = sp.sensor.temp_c  # TEMP_OUT counts -> °C
    return _assemble(n, tau0, c(ts), c(tmin), c(tmax), g, a, source=source, where=where, warns=warns,
                     info=info)
