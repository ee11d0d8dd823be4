"""Noise characterisation: Allan deviation, noise read-offs, amplitude spectra, ``benchtool noise``.

One concern a module:

- :mod:`.allan`: the Allan deviation of a series held in memory;
- :mod:`.edf`: noise identification (lag-1, B1) and confidence intervals (Greenhall EDF, chi-squared);
- :mod:`.readoff`: white noise (ARW / VRW), bias instability and rate random walk read off a curve;
- :mod:`.spectrum`: amplitude spectra and the track spectral check;
- :mod:`.static`: the static part of a capture (in memory);
- :mod:`.report`: the noise report's data; :mod:`.text` its text; :mod:`.kalibr` its Kalibr block;
- :mod:`.spill` and :mod:`.streamed`: the same figures in bounded memory for captures of any length;
- :mod:`.live`: the live Allan deviation preview of the guided session;
- :mod:`.cli`: ``benchtool noise``.

Each module's docstring gives its method (Stable32 stop ratios and noise identification, the
Greenhall & Riley EDF, the IEEE Std 952 read-offs, the spectrum's normalisation).
"""

from .edf import NOISE_ID_MIN_POINTS, ONE_SIGMA_CI, PM_ID_MIN_POINTS, chi2_interval, edf_greenhall, noise_id_b1, noise_id_lag1  # noqa: F401
from .allan import AllanDeviation, STOP_RATIO_NONOVERLAPPING, STOP_RATIO_OVERLAPPING, allan_deviation, octave_m  # noqa: F401
from .readoff import AxisNoise, BiasInstability, IEEE952_BI_FACTOR, RRW_SLOPE_TOL, RandomWalk, WHITE_SLOPE_TOL, WhiteNoise, axis_noise, bias_instability, random_walk, white_noise  # noqa: F401
from .spectrum import amplitude_spectrum, spectral_check  # noqa: F401
from .static import STILL_ACCEL_G, STILL_BLOCK_S, STILL_GYRO_DPS, WARMUP_SMOOTH_S, WARMUP_TOL_C, is_still, static_part, warmup_end  # noqa: F401
from .report import AXES, CONVENTIONS, DATASHEET, G0, imported_device, noise_report  # noqa: F401
from .text import format_report, temp_range_text  # noqa: F401
from .kalibr import kalibr_yaml  # noqa: F401
from .spill import SPILL_CHANNELS, Spill, spill_capture, static_range  # noqa: F401
from .streamed import analysis_threads, axis_noise_streamed, noise_report_spill, noise_report_streamed  # noqa: F401
from .live import LiveAllan  # noqa: F401
from .cli import cli_noise  # noqa: F401

__all__ = [
    "AllanDeviation", "WhiteNoise", "BiasInstability", "RandomWalk", "AxisNoise",
    "allan_deviation", "octave_m", "edf_greenhall", "noise_id_lag1", "noise_id_b1", "chi2_interval",
    "white_noise", "bias_instability", "random_walk", "axis_noise",
    "amplitude_spectrum", "spectral_check", "static_part", "noise_report", "format_report",
    "kalibr_yaml", "cli_noise",
]

# the guided session's long static step reads a spill's block means (benchtool.procedure.steps)
from .spill import _spill_block_means  # noqa: E402,F401
