"""Analog Devices ADIS16405 facts, from the datasheet (Rev. B): its :class:`SensorModel` ``SENSOR``.

Everything here is a fact about the part (register layout, scales, flags, noise figures); the
conversions between raw burst words and physical units are the description's methods
(:mod:`benchtool.sensors.model`), and the module-level names are the same facts for code written
against this part (the tests, the simulated ADIS16405's defaults). Nothing here does I/O. These
facts belong to this part only: an imported recording (another IMU) never gets them (its bias
instability is measured from its own static capture, its priors are the wide ones).

Which figures were checked against a public source (a search of stored public pages and code,
December 2026), and which were not:

* Verified: the output scales (gyro 0.05 °/s per LSB at ±300 °/s, accelerometer 3.333 mg, magnetometer
  0.5 mgauss, TEMP_OUT 0.14 °C with 25 °C at 0, supply 2.418 mV, AUX ADC 0.806 mV) and the calibration
  register addresses (XGYRO_OFF 0x1A ... ZMAGN_HIF 0x2A): the Linux kernel's IIO driver, which maps
  "adis16405" to its ADIS16400 chip info (drivers/iio/imu/adis16400.c, "Analog Devices ADIS16400/5
  IMU SPI driver", and the older adis16400.h register list); the
  default rate of 819.2 SPS: the datasheet's Theory of Operation, ADIS16400/ADIS16405 Rev. B page 10
  (https://www.omo-ic.com/pdf/293192/ADIS16400BMLZ/P10-P12.html).
* Corroborated only by a sibling part: the gyro's axis-to-axis alignment < 0.05° is the ADIS16407's
  feature line (same gyro family, https://manualmachine.com/analogdevices/adis16407/8420952-service-manual);
  not seen in an ADIS16405 source.
* Not verified (no ADIS16400/5 specification table found; from memory of the datasheet): the
  axis-to-frame alignment ±0.5° (gyro and accelerometer) and accelerometer axis-to-axis 0.2°, in-run
  bias stability 0.007 °/s, ARW 2 °/√hr, output noise 0.9 °/s rms, bias tempco 0.01 °/s/°C, the
  scale-factor tempco 40 ppm/°C (used as a bound in sources/thermal_sim.py),
  g-sensitivity 0.05 °/s/g, accelerometer noise 9 mg rms, magnetometer noise 1.25 mgauss rms; and the
  offset registers' widths and weights (XGYRO_OFF 13 bits at 0.0125 °/s, XACCL_OFF 12 bits at
  3.33 mg, XMAGN_HIF 14 bits at 0.5 mgauss): note the kernel driver sign-extends every one of these
  registers from bit 11 (12 bits) for all the parts it serves, which neither confirms nor settles
  the 13- and 14-bit widths used here.
"""

from __future__ import annotations

import numpy as np

from . import model as _m
from .model import DeviceInfo, Finding, REFUSE, SensorModel, WARN, from_register, to_register  # noqa: F401

MODEL = "ADIS16405"

# Burst read (DIN 0x3E00): 12 words in this order.
BURST_COMMAND = 0x3E00
BURST_WORDS = (
    "SUPPLY_OUT",
    "XGYRO_OUT", "YGYRO_OUT", "ZGYRO_OUT",
    "XACCL_OUT", "YACCL_OUT", "ZACCL_OUT",
    "XMAGN_OUT", "YMAGN_OUT", "ZMAGN_OUT",
    "TEMP_OUT",
    "AUX_ADC",
)
N_WORDS = len(BURST_WORDS)
W_SUPPLY, W_GYRO, W_ACCEL, W_MAG, W_TEMP, W_AUX = 0, slice(1, 4), slice(4, 7), slice(7, 10), 10, 11

ND_BIT = 0x8000  # new data
EA_BIT = 0x4000  # error/alarm

# Register addresses (lower byte of each 16-bit register).
REGISTERS = {"SUPPLY_OUT": 0x02, "SMPL_PRD": 0x36, "SENS_AVG": 0x38, "MSC_CTRL": 0x34, "PROD_ID": 0x56}
REG_SUPPLY_OUT, REG_SMPL_PRD, REG_SENS_AVG, REG_MSC_CTRL, REG_PROD_ID = REGISTERS.values()

# PROD_ID reads 0x4015 (16405 decimal). The datasheet prints 0x4105, a typo: accept 0x4015 only,
# warn on anything else.
PROD_ID = 0x4015
PROD_ID_DATASHEET_TYPO = 0x4105

# Scales (and the accelerometer's range; TEMP_OUT reads 0 at 25 °C).
GYRO_DPS_PER_LSB = {300: 0.05, 150: 0.025, 75: 0.0125}
ACCEL_G_PER_LSB, ACCEL_RANGE_G = 0.00333, 18.0
MAG_GAUSS_PER_LSB = 0.0005
TEMP_C_PER_LSB, TEMP_C_AT_ZERO = 0.14, 25.0
SUPPLY_V_PER_LSB, AUX_V_PER_LSB = 0.002418, 0.000806

# SENS_AVG bits [10:8] select the gyro range.
_SENS_AVG_RANGE = {0b100: 300, 0b010: 150, 0b001: 75}

# Sample clock: t_s = t_b * (N_s + 1), t_b = 0.61035 ms (SMPL_PRD bit 7 = 0) or 18.921 ms (bit 7 = 1).
# The default SMPL_PRD = 0x0001 gives 1.2207 ms, i.e. 819.2 SPS.
TIME_BASE_S = (0.61035e-3, 18.921e-3)
INTERNAL_RATE_HZ = 1.0 / TIME_BASE_S[0]  # 1638.4 Hz

# Noise and error figures (typical): the gyro's angle random walk, in-run bias stability and output
# noise; its bias tempco and g-sensitivity; the accelerometer's and the magnetometer's output noise.
ARW_DEG_PER_SQRT_HR, BIAS_STABILITY_DPS, OUTPUT_NOISE_DPS_RMS = 2.0, 0.007, 0.9
BIAS_TEMPCO_DPS_PER_C, G_SENSITIVITY_DPS_PER_G = 0.01, 0.05
ACCEL_NOISE_G_RMS, MAG_NOISE_GAUSS_RMS = 0.009, 0.00125

# Alignment (datasheet Rev. B, typical). Axis-to-axis: the non-orthogonality inside one triad;
# axis-to-frame (package): each triad's axes against the package's. What a calibration against the
# accelerometer (gravity) sees is the gyro relative to the accelerometer frame, which carries both
# triads' axis-to-frame errors: up to their sum, an order of magnitude above the gyro's axis-to-axis.
GYRO_AXIS_TO_AXIS_DEG = 0.05
GYRO_AXIS_TO_FRAME_DEG = 0.5
ACCEL_AXIS_TO_AXIS_DEG = 0.2
ACCEL_AXIS_TO_FRAME_DEG = 0.5
GYRO_TO_ACCEL_ALIGNMENT_DEG = GYRO_AXIS_TO_FRAME_DEG + ACCEL_AXIS_TO_FRAME_DEG

# --- user calibration registers (offsets the part adds to its outputs) ------------------------------
# Addresses: ADIS16405 register map (the kernel's adis16400.h names the same: XGYRO_OFF 0x1A ...
# ZMAGN_HIF 0x2A). Each holds a twos-complement correction that the part *adds* to the sensor's
# output (a precision auto-null leaves -bias in XGYRO_OFF), so removing a bias b writes -b / LSB.
# Widths and weights from the datasheet's register descriptions: gyro offsets 13 bits at 1/4 of the
# output LSB (0.0125 °/s at ±300 °/s), accelerometer offsets 12 bits at 3.33 mg, magnetometer
# hard-iron factors 14 bits at 0.5 mgauss (the output LSBs).
OFFSET_REGISTERS = {
    "XGYRO_OFF": 0x1A, "YGYRO_OFF": 0x1C, "ZGYRO_OFF": 0x1E,
    "XACCL_OFF": 0x20, "YACCL_OFF": 0x22, "ZACCL_OFF": 0x24,
    "XMAGN_HIF": 0x26, "YMAGN_HIF": 0x28, "ZMAGN_HIF": 0x2A,
}
GYRO_OFF_BITS, ACCL_OFF_BITS, MAGN_HIF_BITS = 13, 12, 14
ACCL_OFF_G_PER_LSB = ACCEL_G_PER_LSB
MAGN_HIF_GAUSS_PER_LSB = MAG_GAUSS_PER_LSB

SENSOR = SensorModel(
    name=MODEL, product_id=PROD_ID, product_id_aliases={PROD_ID_DATASHEET_TYPO: "the datasheet's misprint"},
    burst_command=BURST_COMMAND, burst_words=BURST_WORDS,
    gyro_words=W_GYRO, accel_words=W_ACCEL, mag_words=W_MAG, temp_word=W_TEMP, supply_word=W_SUPPLY, aux_word=W_AUX,
    gyro_bits=14, accel_bits=14, mag_bits=14, temp_bits=12, supply_bits=14, aux_bits=12,
    nd_bit=ND_BIT, ea_bit=EA_BIT,
    gyro_dps_per_lsb=GYRO_DPS_PER_LSB, range_codes=_SENS_AVG_RANGE,
    accel_g_per_lsb=ACCEL_G_PER_LSB, accel_range_g=ACCEL_RANGE_G, mag_gauss_per_lsb=MAG_GAUSS_PER_LSB,
    temp_c_per_lsb=TEMP_C_PER_LSB, temp_c_at_zero=TEMP_C_AT_ZERO,
    supply_v_per_lsb=SUPPLY_V_PER_LSB, aux_v_per_lsb=AUX_V_PER_LSB,
    time_base_s=TIME_BASE_S, default_smpl_prd=0x0001, default_sens_avg=0x0402, default_msc_ctrl=0x0006,
    registers=REGISTERS,
    offset_registers=OFFSET_REGISTERS, gyro_off_bits=GYRO_OFF_BITS, accl_off_bits=ACCL_OFF_BITS,
    magn_hif_bits=MAGN_HIF_BITS, gyro_off_fraction_of_lsb=0.25,
    arw_deg_per_sqrt_hr=ARW_DEG_PER_SQRT_HR, bias_stability_dps=BIAS_STABILITY_DPS,
    output_noise_dps_rms=OUTPUT_NOISE_DPS_RMS, bias_tempco_dps_per_c=BIAS_TEMPCO_DPS_PER_C,
    g_sensitivity_dps_per_g=G_SENSITIVITY_DPS_PER_G, accel_noise_g_rms=ACCEL_NOISE_G_RMS,
    mag_noise_gauss_rms=MAG_NOISE_GAUSS_RMS,
    gyro_axis_to_axis_deg=GYRO_AXIS_TO_AXIS_DEG, gyro_axis_to_frame_deg=GYRO_AXIS_TO_FRAME_DEG,
    accel_axis_to_axis_deg=ACCEL_AXIS_TO_AXIS_DEG, accel_axis_to_frame_deg=ACCEL_AXIS_TO_FRAME_DEG,
    prior_scale_sigma=0.02, prior_cross_sigma_axis_to_axis=0.001,  # 0.05° = 0.00087 rad, rounded up
    # the accelerometer's scale (±0.5 %) and misalignment (±0.2°) tilt the gravity direction by
    # ~0.1-0.2° depending on the orientation: sized by Monte Carlo on the simulated ADIS16405
    # (tests/test_fit.py); the misalignment's share, what a bias-and-scale calibration leaves
    accel_sys_sigma_g=0.0025, accel_misalign_sigma_g=0.002,
    iio_names=("adis16405",), spi_sclk_hz=1_000_000,
)

DEFAULT_INFO = SENSOR.default_info

# --- the description's methods under this part's names ----------------------------------------------
gyro_range_dps = SENSOR.gyro_range_dps
sens_avg_for_range = SENSOR.sens_avg_for_range
nominal_rate_hz = SENSOR.nominal_rate_hz
check_prod_id = SENSOR.check_prod_id
identity_findings = SENSOR.identity_findings
identify = SENSOR.identify
flags = SENSOR.flags
encode_burst = SENSOR.encode_burst
temp_c_to_lsb = SENSOR.temp_c_to_lsb
offset_register_bits = SENSOR.offset_register_bits


def gyro_off_dps_per_lsb(range_dps: int = 300) -> float:
    """Weight of one XGYRO_OFF count: a quarter of the gyro output's LSB at the current range."""
    return SENSOR.gyro_off_dps_per_lsb(range_dps)


def twos14(words: np.ndarray) -> np.ndarray:
    """Signed value of the 14-bit two's complement field in bits [13:0] (gyro, accelerometer,
    magnetometer); TEMP_OUT's is 12 bits (:func:`benchtool.sensors.model.signed_field`)."""
    return _m.signed_field(words, 14)
