"""A capture spilled to temporary files of the wire's integers, and its static part read from them."""

from __future__ import annotations

import os

import numpy as np

from .. import BenchtoolError
from ..batch import SampleBatch
from .. import sensors
from .static import STILL_ACCEL_G, STILL_BLOCK_S, STILL_GYRO_DPS, WARMUP_SMOOTH_S, WARMUP_TOL_C, static_part


SPILL_CHUNK = 1 << 18  # samples per read in the ADEV passes
SPILL_CHANNELS = ("gx", "gy", "gz", "ax", "ay", "az", "temp")
class Spill:
    """A capture's samples as the wire's integers, one temporary file per channel (deleted on
    close): ``gx gy gz`` gyro LSB, ``ax ay az`` accel LSB, ``temp`` temperature LSB (int16),
    ``flags`` (uint8: 1 stale, 2 alarm, 4 saturated) and ``dt`` (int32 µs since the sample before;
    0 for the first). ``n`` samples; ``gyro_dps_per_lsb`` the capture's scale."""

    def __init__(self, tmpdir=None) -> None:
        import tempfile

        self.tmpdir = tmpdir
        self.files = {k: tempfile.TemporaryFile(dir=tmpdir) for k in SPILL_CHANNELS + ("flags", "dt")}
        self.dtype = {k: np.int16 for k in SPILL_CHANNELS}
        self.dtype["flags"] = np.uint8
        self.dtype["dt"] = np.int32
        self.n = 0
        self.sensor = sensors.default()  # the model of the words spilled (the first batch's)
        self.gyro_dps_per_lsb = self.sensor.gyro_lsb_dps()
        self.gyro_range_dps = float(self.sensor.default_range_dps)
        self._last_t = None

    def add(self, b: SampleBatch) -> None:
        n = len(b)
        if not n:
            return
        if self.n == 0:
            self.gyro_dps_per_lsb, self.gyro_range_dps = b.gyro_dps_per_lsb, b.gyro_range_dps
            self.sensor = b.sensor or self.sensor
        cols = dict(zip(SPILL_CHANNELS, b.lsb_columns("gyro") + b.lsb_columns("accel") + [b.temp_lsb]))
        for k, v in cols.items():
            self.files[k].write(np.ascontiguousarray(v, np.int16))
        fl = (b.stale.astype(np.uint8) | (b.alarm.astype(np.uint8) << 1) | (b.saturated.astype(np.uint8) << 2))
        self.files["flags"].write(fl.tobytes())
        t = b.t_us.astype(np.int64)
        dt = np.diff(t, prepend=t[0] if self._last_t is None else self._last_t)
        self._last_t = int(t[-1])
        self.files["dt"].write(np.clip(dt, -(2 ** 31), 2 ** 31 - 1).astype(np.int32).tobytes())
        self.n += n

    def read(self, k: str, i0: int, i1: int) -> np.ndarray:
        """Samples ``i0..i1`` (clipped to the data) of channel ``k``."""
        i0, i1 = max(0, int(i0)), min(self.n, int(i1))
        dt = np.dtype(self.dtype[k])
        if i1 <= i0:
            return np.zeros(0, dt)
        # pread: no shared file position, so the axes can be analysed in threads
        return np.frombuffer(os.pread(self.files[k].fileno(), (i1 - i0) * dt.itemsize, i0 * dt.itemsize), dtype=dt)

    def flush(self) -> None:
        """Hand every buffered write to the OS (before reading with pread)."""
        for f in self.files.values():
            f.flush()

    def iter_chunks(self, k: str, i0: int, i1: int, size: int = SPILL_CHUNK):
        for a in range(i0, i1, size):
            yield a, self.read(k, a, min(i1, a + size))

    def close(self) -> None:
        for f in self.files.values():
            f.close()

    def __enter__(self) -> "Spill":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def spill_capture(cap, tmpdir=None) -> tuple[Spill, object]:
    """Decode a wire capture once, in chunks, into a :class:`Spill` (with a progress bar on a
    terminal). Returns ``(spill, stream_decode)``; the latter holds the stats and INFO frames."""
    from .. import stream

    sp = Spill(tmpdir)
    try:
        with stream.progress(cap.size_bytes, f"decoding {cap.raw_path.name}") as bar:
            sd = stream.StreamDecode(cap.raw_path, on_bytes=bar.update)
            for b in sd:
                sp.add(b)
        sp.flush()
    except BaseException:
        sp.close()
        raise
    return sp, sd


def _spill_block_means(sp: Spill, k: str, i0: int, i1: int, nb: int) -> np.ndarray:
    """Means (LSB) of consecutive blocks of ``nb`` samples of channel ``k`` over ``i0..i1``."""
    kb = (i1 - i0) // nb
    out = np.empty(kb)
    size = max(nb, SPILL_CHUNK // nb * nb)
    j = 0
    for a in range(i0, i0 + kb * nb, size):
        y = sp.read(k, a, min(i0 + kb * nb, a + size)).astype(np.int64)
        m = y.shape[0] // nb
        out[j:j + m] = y[: m * nb].reshape(m, nb).sum(axis=1) / nb
        j += m
    return out


def _spill_is_still(sp: Spill, i0: int, i1: int, rate_hz: float) -> bool:
    """:func:`is_still` of samples ``i0..i1`` of a spill."""
    nb = max(1, int(round(STILL_BLOCK_S * rate_hz)))
    if i1 - i0 < 2 * nb:
        return True
    for ks, scale, lim in ((("gx", "gy", "gz"), sp.gyro_dps_per_lsb, STILL_GYRO_DPS),
                           (("ax", "ay", "az"), sp.sensor.accel_g_per_lsb, STILL_ACCEL_G)):
        for k in ks:
            g = _spill_block_means(sp, k, i0, i1, nb) * scale
            if np.abs(g - np.median(g)).max() > lim:
                return False
    return True


def _spill_hist(sp: Spill, i0: int, i1: int):
    """(values, counts) of the timestamp steps inside samples ``i0..i1``."""
    from ..stream import DtHistogram

    h = DtHistogram()
    for _, d in sp.iter_chunks("dt", i0 + 1, i1):
        h.add_intervals(d)
    return h.select()


def _spill_rate_hz(sp: Spill, i0: int, i1: int) -> float:
    v, c = _spill_hist(sp, i0, i1)
    if not c.size:
        return float("nan")
    cum = np.cumsum(c)
    tot = int(cum[-1])

    def kth(k: int) -> float:
        return float(v[int(np.searchsorted(cum, k + 1))])

    med = kth(tot // 2) if tot % 2 else (kth(tot // 2 - 1) + kth(tot // 2)) / 2.0
    ok = v < 1.5 * med
    return 1e6 / float(np.dot(v[ok], c[ok]) / c[ok].sum())


def _spill_warmup_end(sp: Spill, rate_hz: float, tol_c: float = WARMUP_TOL_C) -> int:
    """:func:`warmup_end` of a whole spill, streamed."""
    n = sp.n
    if n < 10:
        return 0
    tail = max(int(0.1 * n), int(60 * rate_hz))
    counts = None
    bits = sp.sensor.temp_bits
    lo_v = -(1 << (bits - 1))
    for _, t in sp.iter_chunks("temp", n - min(n, tail), n):
        c = np.bincount(t.astype(np.int64) - lo_v, minlength=1 << bits)
        counts = c if counts is None else counts + c
    cum = np.cumsum(counts)
    tot = int(cum[-1])

    def kth(k: int) -> int:
        return int(np.searchsorted(cum, k + 1)) + lo_v

    med = float(kth(tot // 2)) if tot % 2 else (kth(tot // 2 - 1) + kth(tot // 2)) / 2.0
    final = sp.sensor.temp_c(med)
    w = max(1, min(n, int(WARMUP_SMOOTH_S * rate_hz)))
    half = w // 2
    last = -1
    for s0 in range(0, n, SPILL_CHUNK):
        s1 = min(n, s0 + SPILL_CHUNK)
        i = np.arange(s0, s1)
        a, b = np.clip(i - half, 0, n), np.clip(i - half + w, 0, n)
        lo, hi = int(a[0]), int(b[-1])
        c = np.concatenate(([0], np.cumsum(sp.read("temp", lo, hi), dtype=np.int64)))
        sm = sp.sensor.temp_c((c[b - lo] - c[a - lo]) / np.maximum(b - a, 1))
        out = np.flatnonzero(np.abs(sm - final) > tol_c)
        if out.size:
            last = s0 + int(out[-1])
    return last + 1


def static_range(cap, sp: Spill) -> tuple[int, int, str, list]:
    """:func:`static_part` on a spill: ``(i0, i1, where, warnings)`` (sample positions)."""
    warns: list = []
    n = sp.n
    if n < 2:
        raise BenchtoolError(f"{cap.path}: no samples")
    steps = []
    if getattr(cap, "events", None):
        from ..capture import steps_from_events

        for s in steps_from_events(cap.events):
            if s.get("kind") != "static" or s.get("start_sample") is None or s.get("outcome") == "redo":
                continue
            s = dict(s)
            if s.get("end_sample") is None:
                s["end_sample"], s["unfinished"] = n, True
            steps.append(s)
    if steps:
        st = max(steps, key=lambda s: (s.get("outcome") == "pass", s["end_sample"] - s["start_sample"]))
        i0 = int(min(max(st["start_sample"], 0), n))
        i1 = int(min(max(st["end_sample"], 0), n))
        if st.get("unfinished"):
            warns.append(f"static step '{st['step']}' has no end (the session stopped inside it): "
                         f"using its samples up to the end of the capture")
        elif st.get("outcome") not in ("pass", None):
            warns.append(f"static step '{st['step']}' ended with outcome {st.get('outcome')}")
        where = f"static step '{st['step']}' (samples {i0}..{i1})"
    else:
        rate = _spill_rate_hz(sp, 0, n)
        if _spill_is_still(sp, 0, n, rate):
            i0, i1 = _spill_warmup_end(sp, rate), n
            where = (f"whole capture (still), after the warm-up (from sample {i0}, "
                     f"{i0 / rate:.1f} s)" if i0 else "whole capture (still, no warm-up seen)")
        else:
            # not still throughout and no static step: the segmentation needs the whole batch
            part, where, w2 = static_part(cap)
            i0 = int(part.index[0]) if len(part) else 0
            i1 = i0 + len(part)
            return i0, i1, where, w2
    return i0, i1, where, warns


def _part_checks(cap, sp: Spill, stats, i0: int, i1: int, warns: list) -> None:
    if i1 - i0 > 2 and not _spill_is_still(sp, i0, i1, _spill_rate_hz(sp, i0, i1)):
        warns.append("motion inside the static part (a 1 s mean rate departs > 1 °/s or a 1 s mean "
                     "acceleration > 0.03 g from its median): the noise figures include it")
    stale = alarm = sat = 0
    for _, f in sp.iter_chunks("flags", i0, i1):
        stale += int(np.count_nonzero(f & 1))
        alarm += int(np.count_nonzero(f & 2))
        sat += int(np.count_nonzero(f & 4))
    if stale:
        warns.append(f"{stale} stale samples (ND flag clear) in the static part")
    if alarm:
        warns.append(f"{alarm} samples with the alarm flag in the static part")
    if sat:
        warns.append(f"{sat} saturated samples in the static part")
    if stats.crc_errors:
        warns.append(f"{stats.crc_errors} CRC errors in the capture")
