"""One sensor model's description (:class:`SensorModel`) and what reads it generically.

A :class:`SensorModel` holds everything the rest of the code knows about one part: its burst layout
(which word carries which channel, how many bits, signed or not, the new-data and alarm flag bits),
its scales per LSB, ranges and range codes, its sample clock, its identification and calibration
registers, its noise and alignment figures (the datasheet's, which size the fit's priors and the
reports' datasheet columns) and its identification policy. The conversions between raw burst
words and physical units are its methods, vectorised with numpy.

:class:`DeviceInfo` is what a bridge reports in an INFO frame (the registers, firmware and unit
serial); its ``sensor`` is the registered model whose product id it carries
(:func:`benchtool.sensors.by_product_id`), so a capture records its model and the decoder picks it.

The bench bridge's SAMPLE frame carries twelve 16-bit burst words (``docs/protocol.md``): a model's
burst must fit those twelve (a longer burst needs a new frame type in :mod:`benchtool.protocol`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

BRIDGE_WORDS = 12  # burst words in one bench-bridge SAMPLE frame

WARN, REFUSE = "warn", "refuse"


# --- raw word <-> value conversions (vectorised, any field width) ------------------------------------

def signed_field(words: np.ndarray, bits: int) -> np.ndarray:
    """Signed value of the ``bits``-wide two's complement field in the words' low bits (int16)."""
    w = np.asarray(words)
    sh = 16 - bits
    if w.dtype == np.uint16:  # the field's sign bit shifted to bit 15, then an arithmetic shift back
        if sh == 0:
            return w.view(np.int16)
        return (w << np.uint16(sh)).view(np.int16) >> np.int16(sh)
    mask, sign = (1 << bits) - 1, 1 << (bits - 1)
    v = (w.astype(np.int32) & mask)
    return (v - ((v & sign) << 1)).astype(np.int16)


def unsigned_field(words: np.ndarray, bits: int) -> np.ndarray:
    """Unsigned value of the ``bits``-wide field in the words' low bits."""
    return (np.asarray(words).astype(np.int32) & ((1 << bits) - 1)).astype(np.int16 if bits < 16 else np.int32)


def encode_signed(values_lsb: np.ndarray, bits: int) -> np.ndarray:
    """Signed counts, clipped to the field, as ``bits``-wide two's complement words (upper bits clear)."""
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    v = np.clip(np.asarray(values_lsb, dtype=np.int64), lo, hi)
    return (v & ((1 << bits) - 1)).astype(np.uint16)


def encode_unsigned(values_lsb: np.ndarray, bits: int) -> np.ndarray:
    return np.clip(np.asarray(values_lsb, dtype=np.int64), 0, (1 << bits) - 1).astype(np.uint16)


def word_flags(words: np.ndarray, nd_bit: int, ea_bit: int) -> tuple[np.ndarray, np.ndarray]:
    """(stale, alarm) per sample from an (N, W) array of burst words that each carry the new-data
    flag ``nd_bit`` and the alarm flag ``ea_bit``: stale if any word's ND is clear, in alarm if any
    word's EA is set."""
    w = np.ascontiguousarray(words, dtype=np.uint16)
    if w.ndim == 2 and w.shape[1] % 4 == 0 and w.shape[1] >= 8:
        # a row's words as u64s: AND / OR them, then fold the four 16-bit lanes
        # (10x faster than a reduction along the short axis)
        v = w.view(np.uint64)
        a = v[:, 0] & v[:, 1]
        o = v[:, 0] | v[:, 1]
        for j in range(2, v.shape[1]):
            a &= v[:, j]
            o |= v[:, j]
        a &= a >> np.uint64(32)
        a &= a >> np.uint64(16)
        o |= o >> np.uint64(32)
        o |= o >> np.uint64(16)
        return (a & np.uint64(nd_bit)) == 0, (o & np.uint64(ea_bit)) != 0
    stale = (w & nd_bit).min(axis=1) == 0
    alarm = (w & ea_bit).max(axis=1) != 0
    return stale, alarm


def to_register(value: int, bits: int) -> int:
    """A signed count as the register's twos-complement word (upper bits clear)."""
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    if not lo <= int(value) <= hi:
        raise ValueError(f"{value} does not fit a {bits}-bit register ({lo}..{hi})")
    return int(value) & ((1 << bits) - 1)


def from_register(word: int, bits: int) -> int:
    """The signed count of a register word (bits above ``bits`` ignored)."""
    v = int(word) & ((1 << bits) - 1)
    return v - (1 << bits) if v & (1 << (bits - 1)) else v


# --- the identification policy's findings ----------------------------------------------------------

@dataclass(frozen=True)
class Finding:
    register: str  # "PROD_ID" or "SENS_AVG"
    level: str  # WARN or REFUSE
    message: str
    forcible: bool = True  # whether force=True may record it anyway
    advice: str = ""  # added to the refusal


# --- the description ----------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SensorModel:
    """Everything benchtool knows about one sensor model (see the module docstring). Units in the
    field names; ``*_per_lsb``: the physical value of one count."""

    name: str
    product_id: int  # what PROD_ID reads
    # burst read: the command word, the words' names in order, each channel's words and width
    burst_command: int
    burst_words: tuple
    gyro_words: slice
    accel_words: slice
    mag_words: slice
    temp_word: int
    supply_word: int
    aux_word: int
    gyro_bits: int
    accel_bits: int
    mag_bits: int
    temp_bits: int
    supply_bits: int
    aux_bits: int
    nd_bit: int  # new data: set in every word of a fresh sample
    ea_bit: int  # error/alarm: set in every word while an alarm is active
    # scales
    gyro_dps_per_lsb: dict  # {range °/s: °/s per LSB}
    range_codes: dict  # {SENS_AVG[10:8] code: range °/s}
    accel_g_per_lsb: float
    accel_range_g: float
    mag_gauss_per_lsb: float
    temp_c_per_lsb: float
    temp_c_at_zero: float
    supply_v_per_lsb: float
    aux_v_per_lsb: float
    # sample clock: t_s = time_base_s[SMPL_PRD bit 7] * (SMPL_PRD[6:0] + 1)
    time_base_s: tuple
    default_smpl_prd: int
    default_sens_avg: int
    default_msc_ctrl: int
    # registers (the lower byte's address of each 16-bit register)
    registers: dict  # {"PROD_ID": addr, "SMPL_PRD": ..., "SENS_AVG": ..., "MSC_CTRL": ..., "SUPPLY_OUT": ...}
    offset_registers: dict  # {"XGYRO_OFF": addr, ...}: user calibration registers the part adds to its outputs
    gyro_off_bits: int
    accl_off_bits: int
    magn_hif_bits: int
    gyro_off_fraction_of_lsb: float  # one XGYRO_OFF count in output LSB at the current range
    # noise and error figures (typical, the datasheet's)
    arw_deg_per_sqrt_hr: float
    bias_stability_dps: float
    output_noise_dps_rms: float
    bias_tempco_dps_per_c: float
    g_sensitivity_dps_per_g: float
    accel_noise_g_rms: float
    mag_noise_gauss_rms: float
    # alignment (typical): axis-to-axis inside a triad, axis-to-frame against the package
    gyro_axis_to_axis_deg: float
    gyro_axis_to_frame_deg: float
    accel_axis_to_axis_deg: float
    accel_axis_to_frame_deg: float
    # the 3d fit's priors for this part (1σ): the gyro's scale-factor error, and the cross-coupling
    # of the gyro's own axis-to-axis figure (``--prior datasheet``); the default cross prior is
    # :attr:`prior_cross_sigma_alignment`
    prior_scale_sigma: float = 0.02
    prior_cross_sigma_axis_to_axis: float = 0.001
    # the fit's allowance (g, per axis, at each rest) for what a session cannot calibrate in this
    # part's accelerometer after its bias (scale and misalignment of datasheet size tilt the gravity
    # direction), and the misalignment's share of it (what remains after a bias-and-scale
    # calibration); None: not described (the fit takes its wide figures, as for an imported IMU)
    accel_sys_sigma_g: float | None = None
    accel_misalign_sigma_g: float | None = None
    # other product ids that identify this model with a warning: {id: why}
    product_id_aliases: dict = field(default_factory=dict)
    iio_names: tuple = ()  # the Linux IIO device names of this part
    spi_sclk_hz: int = 1_000_000  # burst-mode SPI clock limit

    def __repr__(self) -> str:
        return f"SensorModel({self.name!r}, PROD_ID 0x{self.product_id:04X})"

    def __post_init__(self) -> None:
        if len(self.burst_words) != BRIDGE_WORDS:
            raise ValueError(f"{self.name}: a bench-bridge SAMPLE frame carries {BRIDGE_WORDS} burst words, "
                             f"not {len(self.burst_words)}")

    # --- derived figures --------------------------------------------------------------------------
    @property
    def n_words(self) -> int:
        return len(self.burst_words)

    @property
    def product_ids(self) -> tuple:
        """Every PROD_ID that identifies this model (its own first, then the aliases)."""
        return (self.product_id, *self.product_id_aliases)

    @property
    def burst_trigger(self) -> bytes:
        """The burst command as the bytes sent on MOSI (the ADIS16405's ``3E 00``)."""
        return bytes((self.burst_command >> 8, self.burst_command & 0xFF))

    @property
    def internal_rate_hz(self) -> float:
        return 1.0 / self.time_base_s[0]

    @property
    def gyro_to_accel_alignment_deg(self) -> float:
        """The gyro's alignment relative to the accelerometer frame (what a calibration against
        gravity sees): up to the sum of both triads' axis-to-frame figures."""
        return self.gyro_axis_to_frame_deg + self.accel_axis_to_frame_deg

    @property
    def prior_cross_sigma_alignment(self) -> float:
        """The cross-coupling prior (rad, 1σ): the gyro relative to the accelerometer frame, each term
        bounded by :attr:`gyro_to_accel_alignment_deg`, as the sigma of a uniform spread over the bound
        (bound / √3): a unit anywhere inside the specification is at most √3 prior sigmas out."""
        return math.radians(self.gyro_to_accel_alignment_deg) / math.sqrt(3.0)

    @property
    def prior_g_sigma_dps_per_g(self) -> float:
        """The wide zero-mean prior (1σ, °/s/g) on the gyro's g-sensitivity when the fit estimates
        it: ten times the datasheet's figure."""
        return 10.0 * self.g_sensitivity_dps_per_g

    @property
    def default_range_dps(self) -> int:
        return max(self.gyro_dps_per_lsb)

    def gyro_lsb_dps(self, range_dps: float | None = None) -> float:
        """The gyro's °/s per LSB at ``range_dps`` (the default range's for None or a range the
        part has not)."""
        lsb = self.gyro_dps_per_lsb
        return lsb.get(int(range_dps), lsb[self.default_range_dps]) if range_dps is not None \
            else lsb[self.default_range_dps]

    @property
    def default_info(self) -> "DeviceInfo":
        return DeviceInfo(self.product_id, self.default_smpl_prd, self.default_sens_avg, self.default_msc_ctrl)

    def datasheet(self) -> dict:
        """The datasheet figures a noise report compares against."""
        return {"model": self.name,
                "arw_deg_per_sqrt_hr": self.arw_deg_per_sqrt_hr,
                "bias_stability_dps": self.bias_stability_dps,
                "gyro_output_noise_dps_rms": self.output_noise_dps_rms,
                "accel_output_noise_g_rms": self.accel_noise_g_rms}

    # --- registers --------------------------------------------------------------------------------
    def gyro_range_dps(self, sens_avg: int) -> int:
        """Gyro range from SENS_AVG bits [10:8]; an unknown code falls back to the widest range with a
        warning."""
        code = (sens_avg >> 8) & 0b111
        if code not in self.range_codes:
            rng = self.default_range_dps
            warnings.warn(f"SENS_AVG 0x{sens_avg:04X} has no valid range code; assuming ±{rng} °/s")
            return rng
        return self.range_codes[code]

    def sens_avg_for_range(self, range_dps: int, filter_taps_log2: int = 2) -> int:
        code = {v: k for k, v in self.range_codes.items()}[range_dps]
        return (code << 8) | (filter_taps_log2 & 0b111)

    def nominal_rate_hz(self, smpl_prd: int) -> float:
        """Nominal sample rate from SMPL_PRD: 1 / (t_b × (N_s + 1))."""
        tb = self.time_base_s[(smpl_prd >> 7) & 1]
        return 1.0 / (tb * ((smpl_prd & 0x7F) + 1))

    def gyro_off_dps_per_lsb(self, range_dps: int | None = None) -> float:
        """Weight of one gyro offset-register count at the current range."""
        rng = self.default_range_dps if range_dps is None else range_dps
        return self.gyro_dps_per_lsb[rng] * self.gyro_off_fraction_of_lsb

    def offset_weight(self, name: str, range_dps: int | None = None) -> float:
        """Physical value of one count of the offset register ``name`` (``XGYRO_OFF``, ``ACCL_OFF``,
        ``MAGN_HIF``...): °/s at the gyro range, else one output LSB (g, gauss)."""
        if "GYRO" in name:
            return self.gyro_off_dps_per_lsb(range_dps)
        return self.accel_g_per_lsb if "ACCL" in name else self.mag_gauss_per_lsb

    def offset_register_bits(self, name: str) -> int:
        return self.gyro_off_bits if "GYRO" in name else (self.accl_off_bits if "ACCL" in name else self.magn_hif_bits)

    # --- identification policy --------------------------------------------------------------------
    def identity_findings(self, prod_id: int, sens_avg: int | None) -> list[Finding]:
        """What the identification registers say about the part (empty: this model with a valid gyro
        range); ``sens_avg=None`` checks PROD_ID only (the table in :mod:`benchtool.sensors`)."""
        out = []
        if prod_id in (0x0000, 0xFFFF):
            out.append(Finding("PROD_ID", REFUSE, f"PROD_ID reads 0x{prod_id:04X}: no sensor answers on the SPI bus "
                                                  f"(check the cable, the sensor's supply and the chip select)"))
        elif prod_id in self.product_id_aliases:
            out.append(Finding("PROD_ID", WARN, f"PROD_ID reads 0x{prod_id:04X} ({self.product_id_aliases[prod_id]}); "
                                                f"an {self.name} reads 0x{self.product_id:04X}"))
        elif prod_id != self.product_id:
            out.append(Finding("PROD_ID", REFUSE, f"PROD_ID reads 0x{prod_id:04X} ({prod_id}), not "
                                                  f"0x{self.product_id:04X}: this is not an {self.name}",
                               advice=" (pass force=True to record it anyway)"))
        if sens_avg is not None:
            code = (sens_avg >> 8) & 0b111
            if code not in self.range_codes:
                valid = ", ".join(f"{c:03b}" for c in self.range_codes)
                out.append(Finding("SENS_AVG", REFUSE, f"SENS_AVG reads 0x{sens_avg:04X}: bits [10:8] = {code:03b} is "
                                                       f"not a gyro range code ({valid}), so the scale of the samples "
                                                       f"is unknown", forcible=False))
        return out

    def check_prod_id(self, prod_id: int) -> str | None:
        """None if PROD_ID is this model's, else the one-line finding of :meth:`identity_findings`."""
        found = [f for f in self.identity_findings(prod_id, None) if f.register == "PROD_ID"]
        return found[0].message if found else None

    def identify(self, prod_id: int, sens_avg: int, *, where: str = "", force: bool = False,
                 can_refuse: bool = True) -> list[str]:
        """Apply the policy: return the warnings (each prefixed ``where: ``), raise BenchtoolError on a
        refusal when ``can_refuse``."""
        from .. import BenchtoolError

        pre = f"{where}: " if where else ""
        warnings_ = []
        for f in self.identity_findings(prod_id, sens_avg):
            msg = pre + f.message
            if f.level == REFUSE and can_refuse:
                if not (force and f.forcible):
                    raise BenchtoolError(msg + f.advice)
                msg += "; continuing because force was given"
            warnings_.append(msg)
        return warnings_

    # --- burst words <-> counts and units (vectorised) ----------------------------------------------
    def gyro_lsb(self, words: np.ndarray) -> np.ndarray:
        return signed_field(words[:, self.gyro_words], self.gyro_bits)

    def gyro_lsb_columns(self, words: np.ndarray) -> list:
        """The gyro's three axes as contiguous (N,) columns, word column by word column."""
        first = self.gyro_words.start
        return [signed_field(words[:, first + j], self.gyro_bits) for j in range(3)]

    def accel_lsb(self, words: np.ndarray) -> np.ndarray:
        return signed_field(words[:, self.accel_words], self.accel_bits)

    def accel_lsb_columns(self, words: np.ndarray) -> list:
        first = self.accel_words.start
        return [signed_field(words[:, first + j], self.accel_bits) for j in range(3)]

    def mag_lsb(self, words: np.ndarray) -> np.ndarray:
        return signed_field(words[:, self.mag_words], self.mag_bits)

    def temp_lsb(self, words: np.ndarray) -> np.ndarray:
        return signed_field(words[:, self.temp_word], self.temp_bits)

    def supply_lsb(self, words: np.ndarray) -> np.ndarray:
        return unsigned_field(words[:, self.supply_word], self.supply_bits)

    def aux_lsb(self, words: np.ndarray) -> np.ndarray:
        return unsigned_field(words[:, self.aux_word], self.aux_bits)

    def flags(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stale, alarm) per sample from an (N, words) array of burst words."""
        return word_flags(words, self.nd_bit, self.ea_bit)

    def temp_c(self, temp_lsb) -> np.ndarray:
        return self.temp_c_at_zero + temp_lsb * self.temp_c_per_lsb

    def temp_c_to_lsb(self, temp_c: np.ndarray) -> np.ndarray:
        return np.rint((np.asarray(temp_c) - self.temp_c_at_zero) / self.temp_c_per_lsb).astype(np.int64)

    def fresh_words(self, n: int) -> np.ndarray:
        """(n, words) all zero but the new-data flag: fresh samples reading nothing."""
        words = np.zeros((n, self.n_words), np.uint16)
        words |= np.uint16(self.nd_bit)
        return words

    def encode_burst(self, gyro_lsb, accel_lsb, mag_lsb, temp_lsb, supply_lsb, aux_lsb=None,
                     new_data=True, alarm=False) -> np.ndarray:
        """Build (N, words) burst words, flags included, from integer readings (LSB)."""
        gyro_lsb = np.atleast_2d(gyro_lsb)
        n = gyro_lsb.shape[0]
        w = np.zeros((n, self.n_words), dtype=np.uint16)
        w[:, self.supply_word] = encode_unsigned(supply_lsb, self.supply_bits)
        w[:, self.gyro_words] = encode_signed(gyro_lsb, self.gyro_bits)
        w[:, self.accel_words] = encode_signed(np.atleast_2d(accel_lsb), self.accel_bits)
        w[:, self.mag_words] = encode_signed(np.atleast_2d(mag_lsb), self.mag_bits)
        w[:, self.temp_word] = encode_signed(temp_lsb, self.temp_bits)
        w[:, self.aux_word] = 0 if aux_lsb is None else encode_unsigned(aux_lsb, self.aux_bits)
        nd = np.broadcast_to(np.asarray(new_data, dtype=bool), (n,))
        ea = np.broadcast_to(np.asarray(alarm, dtype=bool), (n,))
        w |= np.where(nd, self.nd_bit, 0).astype(np.uint16)[:, None]
        w |= np.where(ea, self.ea_bit, 0).astype(np.uint16)[:, None]
        return w


@dataclass(frozen=True)
class DeviceInfo:
    """What a bridge reports about the sensor (from an INFO frame); ``sensor`` is the registered model
    its PROD_ID names (the default model, the ADIS16405, for a PROD_ID no model claims)."""

    prod_id: int
    smpl_prd: int
    sens_avg: int
    msc_ctrl: int
    firmware: str = ""
    serial: str = ""

    @property
    def sensor(self) -> SensorModel:
        from . import by_product_id

        return by_product_id(self.prod_id)

    @property
    def gyro_range_dps(self) -> int:
        return self.sensor.gyro_range_dps(self.sens_avg)

    @property
    def gyro_dps_per_lsb(self) -> float:
        s = self.sensor
        return s.gyro_dps_per_lsb[s.gyro_range_dps(self.sens_avg)]

    @property
    def nominal_rate_hz(self) -> float:
        return self.sensor.nominal_rate_hz(self.smpl_prd)

    @property
    def prod_id_ok(self) -> bool:
        return self.prod_id == self.sensor.product_id

    def to_dict(self) -> dict:
        nominal = self.nominal_rate_hz
        return {
            "model": self.sensor.name,
            "prod_id": self.prod_id,
            "smpl_prd": self.smpl_prd,
            "sens_avg": self.sens_avg,
            "msc_ctrl": self.msc_ctrl,
            "firmware": self.firmware,
            "serial": self.serial,
            "gyro_range_dps": self.gyro_range_dps,
            "nominal_rate_hz": round(nominal, 4) if math.isfinite(nominal) else nominal,
        }
