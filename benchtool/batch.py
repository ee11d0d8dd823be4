"""SampleBatch: the one shape every source yields and every consumer reads.

A batch holds decoded sample frames as numpy arrays (raw LSB and flags) plus the scale needed to
turn them into physical units. Physical arrays are computed on access, so a batch is cheap to make
and to concatenate.

A batch can also carry physical arrays directly (:meth:`SampleBatch.from_physical`: recordings of
other IMUs imported by ``benchtool import``, which are not ADIS16405 words and are never quantised
into them). Such a batch has synthesised ``seq`` (sample count, u16), ``t_us`` (the timestamps in
µs, rounded: ``t_s`` keeps the full float times) and ``words`` (all zero but the ND bit: not stale,
no alarm); its ``*_lsb`` views are the physical values in ADIS16405 LSB units, rounded, for the few
consumers that read raw counts (the calibrated CSV of ``benchtool apply``), and ``saturated`` comes
from the physical rates against ``gyro_range_dps`` (infinite when the source's range is unknown).
Slicing and concatenation keep the physical arrays.

A decoded batch's ``sensor`` is the :class:`~benchtool.sensors.model.SensorModel` its words are in
(the decoder's pick from the INFO frame's PROD_ID; the default model, the ADIS16405, when none is
given): its layout and scales turn the words into units, and the rest of the code reads that
part's facts (datasheet figures, TEMP_OUT resolution) from it. An imported recording's is None:
another IMU, whose facts are its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import sensors
from .sensors.model import DeviceInfo, SensorModel

_LSB_UNITS = sensors.default()  # the LSB units of an imported recording's *_lsb views


@dataclass
class SampleBatch:
    seq: np.ndarray  # (N,) uint16, as sent
    t_us: np.ndarray  # (N,) int64, bridge clock unwrapped (µs), never the nominal rate
    words: np.ndarray  # (N, 12) uint16 burst words as read from the sensor, flags included
    gyro_dps_per_lsb: float = _LSB_UNITS.gyro_lsb_dps()
    gyro_range_dps: float = 300.0
    # Position of each sample in the stream's sample-frame count (0-based), for event bookkeeping.
    index: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)
    # physical arrays of an imported recording (see from_physical): keys t_s, gyro_dps, accel_g,
    # mag_gauss, temp_c and optionally saturated (bool); None for decoded ADIS16405 frames
    phys: dict | None = field(default=None, repr=False, compare=False)
    # the model the words are in (None given: the default model); None for an imported recording
    sensor: SensorModel | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.sensor is None and self.phys is None:
            self.sensor = sensors.default()
        if self.index is None:
            self.index = np.arange(len(self.seq), dtype=np.int64)
        if self.phys is not None:
            for k in ("gyro_dps", "accel_g", "mag_gauss", "temp_c"):
                self._cache[k] = self.phys[k]
            if "saturated" in self.phys:
                self._cache["saturated"] = self.phys["saturated"]

    @property
    def _words_model(self) -> SensorModel:
        """The layout of ``words`` (an imported recording's synthesised words: the default model's)."""
        return self.sensor or _LSB_UNITS

    @property
    def is_physical(self) -> bool:
        """True for a batch that carries physical arrays (an imported recording)."""
        return self.phys is not None

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    # --- raw fields --------------------------------------------------------------------------
    def _get(self, key, fn):
        c = self._cache
        if key not in c:
            c[key] = fn()
        return c[key]

    def _phys_lsb(self, key: str, per_lsb: float, zero: float = 0.0) -> np.ndarray:
        x = np.nan_to_num((self.phys[key] - zero) / per_lsb, nan=0.0, posinf=0.0, neginf=0.0)
        return np.rint(np.clip(x, -(2.0 ** 31 - 1), 2.0 ** 31 - 1)).astype(np.int32)

    def _lsb(self, key: str, phys_key: str, per_lsb: float, decode, zero: float = 0.0) -> np.ndarray:
        """Channel ``key`` in LSB (cached): from the physical values of an imported batch (in the
        default model's LSB units), else ``decode`` (the sensor's) of the burst words."""
        if self.phys is not None:
            return self._get(key, lambda: self._phys_lsb(phys_key, per_lsb, zero))
        return self._get(key, lambda: decode(self.words))

    @property
    def gyro_lsb(self) -> np.ndarray:
        return self._lsb("gyro_lsb", "gyro_dps", self.gyro_dps_per_lsb, self._words_model.gyro_lsb)

    @property
    def accel_lsb(self) -> np.ndarray:
        return self._lsb("accel_lsb", "accel_g", _LSB_UNITS.accel_g_per_lsb, self._words_model.accel_lsb)

    @property
    def mag_lsb(self) -> np.ndarray:
        return self._lsb("mag_lsb", "mag_gauss", _LSB_UNITS.mag_gauss_per_lsb, self._words_model.mag_lsb)

    @property
    def temp_lsb(self) -> np.ndarray:
        return self._lsb("temp_lsb", "temp_c", _LSB_UNITS.temp_c_per_lsb, self._words_model.temp_lsb,
                         _LSB_UNITS.temp_c_at_zero)

    @property
    def supply_lsb(self) -> np.ndarray:
        return self._get("supply_lsb", lambda: self._words_model.supply_lsb(self.words))

    @property
    def aux_lsb(self) -> np.ndarray:
        return self._get("aux_lsb", lambda: self._words_model.aux_lsb(self.words))

    @property
    def stale(self) -> np.ndarray:
        return self._get("flags", lambda: self._words_model.flags(self.words))[0]

    @property
    def alarm(self) -> np.ndarray:
        return self._get("flags", lambda: self._words_model.flags(self.words))[1]

    def lsb_columns(self, which: str) -> list:
        """The ``"gyro"`` or ``"accel"`` LSB as three contiguous (N,) int16 columns: from the
        cached (N, 3) array where there is one, else word column by word column (3x faster than
        converting the (N, 3) slice of the words, and nothing cached)."""
        key = which + "_lsb"
        if self.phys is not None or key in self._cache:
            a = getattr(self, key)
            return [np.ascontiguousarray(a[:, j]) for j in range(a.shape[1])]
        s = self.sensor
        return s.gyro_lsb_columns(self.words) if which == "gyro" else s.accel_lsb_columns(self.words)

    # --- physical units ----------------------------------------------------------------------
    @property
    def t_s(self) -> np.ndarray:
        if self.phys is not None:
            return self.phys["t_s"]
        return self.t_us * 1e-6

    @property
    def gyro_dps(self) -> np.ndarray:
        return self._get("gyro_dps", lambda: self.gyro_lsb * self.gyro_dps_per_lsb)

    @property
    def accel_g(self) -> np.ndarray:
        return self._get("accel_g", lambda: self.accel_lsb * self.sensor.accel_g_per_lsb)

    @property
    def mag_gauss(self) -> np.ndarray:
        return self._get("mag_gauss", lambda: self.mag_lsb * self.sensor.mag_gauss_per_lsb)

    @property
    def temp_c(self) -> np.ndarray:
        return self._get("temp_c", lambda: self.sensor.temp_c(self.temp_lsb))

    @property
    def supply_v(self) -> np.ndarray:
        return self.supply_lsb * self._words_model.supply_v_per_lsb

    @property
    def saturated(self) -> np.ndarray:
        """Samples where any gyro axis reaches the configured range (untrustworthy: clipped)."""
        if self.phys is not None:
            return self._get("saturated", lambda: (np.abs(self.phys["gyro_dps"]) >= self.gyro_range_dps).any(axis=1))
        # in LSB, so checking a batch does not make (and cache) its float rates
        lim = self.gyro_range_dps / self.gyro_dps_per_lsb - 1e-6
        def sat():  # per axis then OR: a reduction along the short axis is 10x slower
            out = None
            for g in self.lsb_columns("gyro"):
                hit = np.abs(g.astype(np.int32)) >= lim
                out = hit if out is None else out | hit
            return out

        return self._get("saturated", sat)

    # --- construction ------------------------------------------------------------------------
    @classmethod
    def empty(cls, gyro_dps_per_lsb: float = 0.05, gyro_range_dps: float = 300.0,
              sensor: SensorModel | None = None) -> "SampleBatch":
        return cls(
            seq=np.zeros(0, np.uint16),
            t_us=np.zeros(0, np.int64),
            words=np.zeros((0, (sensor or _LSB_UNITS).n_words), np.uint16),
            gyro_dps_per_lsb=gyro_dps_per_lsb,
            gyro_range_dps=gyro_range_dps,
            index=np.zeros(0, np.int64),
            sensor=sensor,
        )

    @classmethod
    def from_physical(cls, t_s, gyro_dps, accel_g, mag_gauss=None, temp_c=None, *,
                      gyro_range_dps: float = math.inf, saturated=None) -> "SampleBatch":
        """A batch of physical arrays (an imported recording): times (N,) s, gyro (N, 3) °/s, accel
        (N, 3) g, optional magnetometer (N, 3) gauss (zeros when absent: the fit then goes gravity
        only) and temperature (N,) °C (NaN when absent). ``seq``, ``t_us`` and ``words`` are
        synthesised (see the module docstring); ``saturated`` (N,) bool overrides the check of the
        rates against ``gyro_range_dps``."""
        t = np.ascontiguousarray(t_s, dtype=np.float64).reshape(-1)
        n = t.shape[0]

        def vec(x, what):
            a = np.ascontiguousarray(x, dtype=np.float64)
            if a.shape != (n, 3):
                raise ValueError(f"{what} must be ({n}, 3), not {a.shape}")
            return a

        phys = {"t_s": t, "gyro_dps": vec(gyro_dps, "gyro_dps"), "accel_g": vec(accel_g, "accel_g"),
                "mag_gauss": np.zeros((n, 3)) if mag_gauss is None else vec(mag_gauss, "mag_gauss"),
                "temp_c": np.full(n, np.nan) if temp_c is None else np.ascontiguousarray(temp_c, np.float64).reshape(n)}
        if saturated is not None:
            phys["saturated"] = np.asarray(saturated, bool).reshape(n)
        words = _LSB_UNITS.fresh_words(n)
        seq = (np.arange(n, dtype=np.int64) & 0xFFFF).astype(np.uint16)
        t_us = np.rint(t * 1e6).astype(np.int64)
        return cls(seq, t_us, words, _LSB_UNITS.gyro_lsb_dps(), float(gyro_range_dps),
                   np.arange(n, dtype=np.int64), phys=phys)

    def _phys_slice(self, sl) -> dict | None:
        if self.phys is None:
            return None
        return {k: v[sl] for k, v in self.phys.items()}

    def with_scale(self, info: DeviceInfo) -> "SampleBatch":
        """The same words read as ``info`` says (its model, its gyro range)."""
        if self.phys is not None:  # physical arrays carry their own units
            return self
        return SampleBatch(self.seq, self.t_us, self.words, info.gyro_dps_per_lsb,
                           float(info.gyro_range_dps), self.index, sensor=info.sensor)

    def __getitem__(self, sl) -> "SampleBatch":
        return SampleBatch(self.seq[sl], self.t_us[sl], self.words[sl], self.gyro_dps_per_lsb,
                           self.gyro_range_dps, self.index[sl], phys=self._phys_slice(sl), sensor=self.sensor)

    @classmethod
    def concat(cls, batches: list["SampleBatch"]) -> "SampleBatch":
        batches = [b for b in batches if len(b)]
        if not batches:
            return cls.empty()
        b0 = batches[0]
        phys = None
        if all(b.phys is not None for b in batches):
            keys = set.intersection(*(set(b.phys) for b in batches))
            phys = {k: np.concatenate([b.phys[k] for b in batches]) for k in keys}
        return cls(
            np.concatenate([b.seq for b in batches]),
            np.concatenate([b.t_us for b in batches]),
            np.concatenate([b.words for b in batches]),
            b0.gyro_dps_per_lsb,
            b0.gyro_range_dps,
            np.concatenate([b.index for b in batches]),
            phys=phys,
            sensor=b0.sensor,
        )
