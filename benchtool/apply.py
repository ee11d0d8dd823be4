"""``benchtool apply``: calibrated rates of a capture to CSV, using a unit's current profile.

Columns: ``t_s`` (bridge clock, unwrapped, as in every SampleBatch), ``seq`` (u16 as sent),
calibrated gyro (°/s), raw gyro (°/s), accel (g, raw), mag (gauss), temperature (°C, the reading),
calibrated accel (g: the profile's ``[accel]`` bias, scale and cross-coupling, and its bias change
with temperature from ``[accel.thermal]``; the raw values where the profile has neither).
With a thermal model the bias (gyro and accel) is taken at each sample's die temperature: the
reading advanced by the model's fitted lag (``lag_s``, ``T_read + lag_s dT/dt``; see
:func:`benchtool.thermal.die_temp_c`), clamped to the fitted range.

The text is built with numpy, not row by row: every column is a fixed-point integer (raw columns
exactly, from their LSB; calibrated gyro rounded to 1e-6 °/s), turned into digit bytes in bulk and
compacted: ~1 s per million rows formatted (a 1-hour capture, 2.9 M rows, 360 MB, is written in
~4-5 s including decoding), against ~3.5 s per million rows with ``np.savetxt``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from . import BenchtoolError
from . import stream
from .capture import open_capture
from .safeio import atomic_write, output_target
from .profiles import correct_accel, correct_rates, load_profile
from . import sensors
from .thermal import RangeTally, ScaleTally

HEADER = ("t_s,seq,gyro_x_dps,gyro_y_dps,gyro_z_dps,raw_gyro_x_dps,raw_gyro_y_dps,raw_gyro_z_dps,"
          "accel_x_g,accel_y_g,accel_z_g,mag_x_gauss,mag_y_gauss,mag_z_gauss,temp_c,"
          "cal_accel_x_g,cal_accel_y_g,cal_accel_z_g")
CHUNK_ROWS = 50_000
CORRECTED_DECIMALS = 6

_ZERO, _MINUS, _DOT, _COMMA, _NL = 48, 45, 46, 44, 10


# "0000".."9999" as 4-byte words: one gather gives four ASCII digits.
_LUT4 = np.frombuffer("".join(f"{i:04d}" for i in range(10000)).encode("ascii"), dtype=np.uint32)


def format_fixed(cols: list[np.ndarray], decimals: list[int]) -> bytes:
    """CSV text (one line per row) of integer columns, column ``j`` meaning ``cols[j] / 10**decimals[j]``.

    Vectorised: each field is laid out in a fixed-width byte matrix (sign, integer digits, '.',
    fraction digits, separator) with unused positions 0, then the zeros are dropped. Digits come
    four at a time from a lookup table.
    """
    n = len(cols[0])
    if n == 0:
        return b""
    fields = []
    last = len(cols) - 1
    for j, (v, d) in enumerate(zip(cols, decimals)):
        v = np.asarray(v, dtype=np.int64)
        a = np.abs(v)
        wi = max(1, len(str(int(a.max()) // 10 ** d)))  # integer digits needed
        nd = wi + d
        groups = -(-nd // 4)
        words = np.empty((n, groups), dtype=np.uint32)
        x = a
        for g in range(groups):
            x, r = np.divmod(x, 10000)
            words[:, groups - 1 - g] = _LUT4.take(r)
        digs = words.view(np.uint8)[:, 4 * groups - nd:]
        for k in range(1, wi):  # leading zeros of the integer part -> dropped
            digs[:, wi - 1 - k] *= a >= 10 ** (d + k)
        f = np.zeros((n, 1 + nd + (1 if d else 0) + 1), dtype=np.uint8)
        f[:, 0] = np.where(v < 0, _MINUS, 0)
        f[:, 1:1 + wi] = digs[:, :wi]
        if d:
            f[:, 1 + wi] = _DOT
            f[:, 2 + wi:2 + wi + d] = digs[:, wi:]
        f[:, -1] = _NL if j == last else _COMMA
        fields.append(f)
    m = np.concatenate(fields, axis=1)
    return m[m != 0].tobytes()


def _gyro_lsb_units(dps_per_lsb: float) -> tuple[int, int]:
    """(multiplier, decimals) with lsb * multiplier / 10**decimals == lsb * dps_per_lsb exactly."""
    for d in range(1, 9):
        mult = dps_per_lsb * 10 ** d
        if abs(mult - round(mult)) < 1e-9:
            return int(round(mult)), d
    raise ValueError(f"gyro scale {dps_per_lsb} has no short decimal form")


def _physical_chunks(batch, profile: dict, chunk_rows: int):
    """An imported recording's rows: its values are floats, not ADIS16405 LSB, so they are written
    as such (an absent temperature as nan)."""
    import io

    fmt = ["%.6f", "%d"] + ["%.6f"] * 6 + ["%.6f"] * 3 + ["%.6f"] * 3 + ["%.3f"] + ["%.6f"] * 3
    for i in range(0, len(batch), chunk_rows):
        b = batch[i:i + chunk_rows]
        corr = correct_rates(profile, b.gyro_dps, b.accel_g, b.temp_c, b.t_s)
        acal = correct_accel(profile, b.accel_g, b.temp_c, b.t_s)
        cols = np.column_stack([b.t_s, b.seq.astype(np.int64), corr,
                                b.gyro_dps, b.accel_g, b.mag_gauss, b.temp_c, acal])
        buf = io.BytesIO()
        np.savetxt(buf, cols, fmt=fmt, delimiter=",")
        yield buf.getvalue()


def csv_chunks(batch, profile: dict, chunk_rows: int = CHUNK_ROWS):
    """Yield the CSV body (bytes) in chunks of ``chunk_rows`` rows."""
    s = getattr(batch, "sensor", None) or sensors.default()  # whose LSB the words are in
    gmult, gdec = _gyro_lsb_units(batch.gyro_dps_per_lsb)
    amult, adec = int(round(s.accel_g_per_lsb * 1e5)), 5
    mmult, mdec = int(round(s.mag_gauss_per_lsb * 1e4)), 4
    tmult, tdec = int(round(s.temp_c_per_lsb * 100)), 2
    t0 = int(round(s.temp_c_at_zero * 100))
    assert abs(amult / 1e5 - s.accel_g_per_lsb) < 1e-12 and abs(mmult / 1e4 - s.mag_gauss_per_lsb) < 1e-12
    assert abs(tmult / 100 - s.temp_c_per_lsb) < 1e-12
    if getattr(batch, "is_physical", False):
        yield from _physical_chunks(batch, profile, chunk_rows)
        return
    for i in range(0, len(batch), chunk_rows):
        b = batch[i:i + chunk_rows]
        corr = correct_rates(profile, b.gyro_dps, b.accel_g, b.temp_c, b.t_s)
        corr_i = np.rint(corr * 10 ** CORRECTED_DECIMALS).astype(np.int64)
        acal_i = np.rint(correct_accel(profile, b.accel_g, b.temp_c, b.t_s) * 10 ** CORRECTED_DECIMALS).astype(np.int64)
        g = b.gyro_lsb.astype(np.int64) * gmult
        acc = b.accel_lsb.astype(np.int64) * amult
        mag = b.mag_lsb.astype(np.int64) * mmult
        temp = t0 + b.temp_lsb.astype(np.int64) * tmult
        cols = [b.t_us.astype(np.int64), b.seq.astype(np.int64),
                corr_i[:, 0], corr_i[:, 1], corr_i[:, 2], g[:, 0], g[:, 1], g[:, 2],
                acc[:, 0], acc[:, 1], acc[:, 2], mag[:, 0], mag[:, 1], mag[:, 2], temp,
                acal_i[:, 0], acal_i[:, 1], acal_i[:, 2]]
        decs = [6, 0] + [CORRECTED_DECIMALS] * 3 + [gdec] * 3 + [adec] * 3 + [mdec] * 3 + [tdec] + [CORRECTED_DECIMALS] * 3
        yield format_fixed(cols, decs)


def write_csv(path: str | os.PathLike, batch, profile: dict) -> int:
    """Write the calibrated CSV atomically (temp file in the same directory, fsync, rename).
    Returns the number of rows. ``batch``: a SampleBatch, or an iterable of them (a capture
    decoded in chunks: memory independent of its length)."""
    rows = [0]
    batches = [batch] if hasattr(batch, "t_us") else batch

    def chunks():
        yield (HEADER + "\n").encode("ascii")
        for b in batches:
            rows[0] += len(b)
            yield from csv_chunks(b, profile)

    atomic_write(path, chunks(), what="--out")
    return rows[0]


def cli_apply(args) -> int:
    t_start = time.perf_counter()
    out = Path(args.out)
    if out.is_dir():
        raise BenchtoolError(f"--out {out} is a directory; give a file name such as {out / 'rates.csv'}")
    # the write policy: a regular file (or a symlink to one, written through), never a device
    # node, FIFO or directory; checked before any work
    target = output_target(out, "--out")
    profile = load_profile(args.profiles, args.profile)  # validated: an invalid profile is refused
    cap = open_capture(args.capture)
    cap_root = cap.path.resolve() if cap.is_session else cap.raw_path.resolve()
    o = target.resolve()
    if o == cap.raw_path.resolve() or (cap.is_session and cap_root in o.parents):
        raise BenchtoolError(f"--out {out} would overwrite the capture; write the CSV elsewhere")
    want = profile.get("device", {}).get("serial")
    if cap.is_imported:
        d = cap.decoded
        if not len(d.batch):
            raise BenchtoolError(f"capture {cap.path} holds no sample frames")
        info = d.info
    else:  # a wire capture of any length: decoded and written in chunks (bounded memory)
        info, has_samples = stream.probe(cap.raw_path)
        if not has_samples:
            raise BenchtoolError(f"capture {cap.path} holds no sample frames")
    if info is not None and info.serial and want and info.serial != want:
        raise BenchtoolError(f"capture {cap.path} is from unit {info.serial}, but the profile is for {want}")
    # temperatures outside the thermal models' ranges (clamped): counted
    tallies = [t for t in (RangeTally(profile), RangeTally(profile, "accel")) if t.model is not None]
    scale_tally = ScaleTally(profile)
    span: list = []  # the first and last sample's t_us
    rng = None

    def observed(batches):
        nonlocal rng
        for b in batches:
            if len(b):
                span[:] = [span[0] if span else int(b.t_us[0]), int(b.t_us[-1])]
                rng = b.gyro_range_dps
                for t in tallies:
                    t.add(b.temp_c)
                scale_tally.add(b.temp_c)
            yield b

    if cap.is_imported:
        n = write_csv(out, observed([d.batch]), profile)
        st = d.stats
    else:
        with stream.progress(cap.size_bytes, f"writing {out.name}") as bar:
            sd = stream.StreamDecode(cap.raw_path, on_bytes=bar.update)
            n = write_csv(out, observed(sd), profile)
        st = sd.stats
    dt = time.perf_counter() - t_start
    dur = float(span[1] - span[0]) * 1e-6
    print(f"wrote {n} rows ({dur:.3f} s of data) to {out} using profile {want} "
          f"(created {profile.get('created')}) in {dt:.2f} s", file=sys.stdout)
    for t in tallies:
        tw = t.warning()
        what = "gyro" if t.quantity == "gyro" else "accelerometer"
        if tw:
            print(f"warning: {tw}", file=sys.stderr)
        else:
            lag = (f" (the reading advanced by the fitted {t.model.lag_s:g} s lag)" if t.model.lag_s else "")
            print(f"{what} bias corrected with the unit's thermal model at each sample's temperature{lag}",
                  file=sys.stdout)
    for line, warn in scale_tally.lines():
        print(f"warning: {line}" if warn else line, file=sys.stderr if warn else sys.stdout)
    if st.saturated:
        print(f"warning: {st.saturated} samples are saturated (±{rng:.0f} °/s); "
              f"their calibrated rates are not trustworthy", file=sys.stderr)
    return 0
