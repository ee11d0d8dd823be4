"""A second sensor model, as the file ``benchtool/sensors/<model>.py`` that would add it would read.

The skeleton of adding, say, an ADIS16448 or ADIS16470: one module naming its
:class:`~benchtool.sensors.model.SensorModel` ``SENSOR`` (the package registers every such module
it holds). This one is made up, "ADIS16xxx-FAKE", and differs from the ADIS16405 in every fact the
decode -> replay path reads: its PROD_ID, the order of its burst words, its scales, ranges and range
codes, its sample clock (1 kHz by default), its TEMP_OUT resolution and its noise and alignment
figures. The tests register it for their run only (``tests/test_sensor_model.py``).
"""

from benchtool.sensors.model import SensorModel

SENSOR = SensorModel(
    name="ADIS16xxx-FAKE",
    product_id=0x4A11,
    # burst: TEMP_OUT first, then the magnetometer, the gyro, the accelerometer, AUX, the supply
    burst_command=0x3E00,
    burst_words=("TEMP_OUT", "XMAGN_OUT", "YMAGN_OUT", "ZMAGN_OUT", "XGYRO_OUT", "YGYRO_OUT", "ZGYRO_OUT",
                 "XACCL_OUT", "YACCL_OUT", "ZACCL_OUT", "AUX_ADC", "SUPPLY_OUT"),
    temp_word=0, mag_words=slice(1, 4), gyro_words=slice(4, 7), accel_words=slice(7, 10), aux_word=10,
    supply_word=11,
    gyro_bits=14, accel_bits=14, mag_bits=14, temp_bits=12, supply_bits=14, aux_bits=12,
    nd_bit=0x8000, ea_bit=0x4000,
    gyro_dps_per_lsb={450: 0.075, 225: 0.0375},
    range_codes={0b001: 450, 0b010: 225},
    accel_g_per_lsb=0.0025, accel_range_g=10.0, mag_gauss_per_lsb=0.0004,
    temp_c_per_lsb=0.07, temp_c_at_zero=20.0, supply_v_per_lsb=0.002, aux_v_per_lsb=0.0008,
    time_base_s=(0.5e-3, 16.0e-3), default_smpl_prd=0x0001, default_sens_avg=0x0102, default_msc_ctrl=0x0006,
    registers={"SUPPLY_OUT": 0x02, "SMPL_PRD": 0x36, "SENS_AVG": 0x38, "MSC_CTRL": 0x34, "PROD_ID": 0x56},
    offset_registers={"XGYRO_OFF": 0x1A, "YGYRO_OFF": 0x1C, "ZGYRO_OFF": 0x1E,
                      "XACCL_OFF": 0x20, "YACCL_OFF": 0x22, "ZACCL_OFF": 0x24,
                      "XMAGN_HIF": 0x26, "YMAGN_HIF": 0x28, "ZMAGN_HIF": 0x2A},
    gyro_off_bits=16, accl_off_bits=16, magn_hif_bits=16, gyro_off_fraction_of_lsb=0.5,
    arw_deg_per_sqrt_hr=0.9, bias_stability_dps=0.0035, output_noise_dps_rms=0.5,
    bias_tempco_dps_per_c=0.005, g_sensitivity_dps_per_g=0.02, accel_noise_g_rms=0.004,
    mag_noise_gauss_rms=0.001,
    gyro_axis_to_axis_deg=0.03, gyro_axis_to_frame_deg=0.3, accel_axis_to_axis_deg=0.1,
    accel_axis_to_frame_deg=0.4,
    prior_scale_sigma=0.015, prior_cross_sigma_axis_to_axis=0.0006,
    accel_sys_sigma_g=0.0025, accel_misalign_sigma_g=0.002,  # the simulator gives it ADIS16405-sized accel errors
    iio_names=("adis16xxx",),
)
