"""The simulated ADIS16405: a physical error model, a scripted operator hand, file and pty output.

The simulator is a product feature (the demo and all tests run on it), so it models the physics
rather than replaying canned numbers.

Truth
    The attitude is a rotation ``R`` (body -> world) on SO(3) with ``dR/dt = R [w]x`` (body rate
    ``w``). The hand's rate profiles are smooth analytic functions (sums of raised-cosine bumps
    about fixed body axes); the attitude during a motion is integrated once, when the motion is
    queued, with a 4th-order Magnus (commutator) method on a 4096 Hz grid (exact exponential map
    per step, quaternion products by a parallel prefix scan) and evaluated at any sample instant
    by one more Magnus step from the grid. Its error is ~1e-10 deg per 10 s track, far below the
    calibration target (0.5 deg/min). World frame: x magnetic north, y west, z up.

Measurement (per sample, point-sampled at the sensor's actual sample instants)
    gyro   ``w_meas = (I + diag(scale + s (T - 34)) + cross) w_true + bias(T) + wander + G f + n``,
           deg/s; ``bias(T)`` = bias34 + a smooth nonlinear curve of the die temperature with a
           slight up/down hysteresis, ``s`` the scale factor's tempco (thermal_sim.py); ``cross[i][j]`` = sensitivity of axis i to rate about axis j;
           ``G`` (deg/s/g) times the specific force ``f`` (g, body frame); ``wander`` a first-order
           Gauss-Markov process (stationary sigma = in-run bias stability 0.007 deg/s, correlation
           time 100 s); ``n`` white with the datasheet ARW (2.0 deg/sqrt(h)) as the driver:
           per-sample sigma = (ARW/60) * sqrt(fs) = 0.954 deg/s at 819.2 SPS, consistent with the
           datasheet's 0.9 deg/s rms unfiltered output noise. The element clips at
           +-1.05 x range, then the output is quantised to the range's LSB (14 bit, +-8191).
    accel  ``a_meas = (I + diag(scale) + cross) f + bias + n``; ``f = R^T [0, 0, 1] g + lever-arm
           acceleration`` (a level, still unit reads +1 g on Z when Z points up); the motion is a
           rotation about a pivot fixed in the world with the sensor at a small lever arm (a few
           cm), so the hand's translation is the one the rotation implies; per-sample sigma 9 mg
           (the datasheet's full-bandwidth figure: its 330 Hz bandwidth is below the 409.6 Hz
           Nyquist frequency, so it is the per-sample sigma); 3.33 mg/LSB.
    mag    ``m_meas = soft_iron R^T B_world + hard_iron + n``; 0.458 gauss at a 64 deg dip
           (Nitra, Slovakia, where the paper was written); sigma 1.25 mgauss; 0.5 mgauss/LSB.
    temp   first-order heater warm-up of the die from ambient (24..28 deg C) to 34 deg C, tau 25 s
           (or any heater programme: thermal_sim.HeaterProgram); the reading lags the die (8 s),
           sensor noise 0.07 deg C; 0.14 deg C/LSB, 12 bit.  supply ~5.0 V (2.418 mV/LSB); AUX 0.
    The device's SENS_AVG Bartlett averaging is not modelled: the noise figures are the unfiltered
    ones (conservative).

Clocks
    The sensor samples at ``819.2 Hz x (1 + sensor_ppm)`` (seeded, +-3000 ppm; the paper's unit ran
    at -3000 ppm, 816.66 Hz). The bridge timestamps each data-ready with its own clock (off by
    +-50 ppm, u32 us, wrapping, started at a random count) plus latency and ~2 us jitter; seq is
    u16 and wraps. INFO frames are sent at the start and once every 819 samples (~1 s).

Use
    :class:`SimulatedADIS16405` is a stateful sensor: ``advance(n)`` (arrays) / ``read(n)`` (wire
    bytes) generate the next ``n`` samples, vectorised; the hand is commanded with
    :meth:`~SimulatedADIS16405.start_track`, :meth:`~SimulatedADIS16405.hold_still`,
    :meth:`~SimulatedADIS16405.turn`, :meth:`~SimulatedADIS16405.place`.
    :func:`simulate_session` writes a paper-style session, :func:`simulate_many_pose` a many-pose
    one (dozens of short rests); :class:`PtySimulator` streams live on a pseudo-terminal (the bridge drops frames the host does not read; seq shows the gap).

Modules (this package re-exports their public names, so ``benchtool.sources.simulated`` is the one
import for users and tests)
    ``physics``   the constants of the physical model and the unit's error set (:class:`SimErrors`)
    ``quat``      quaternion helpers and seeded generators
    ``hand``      the scripted hand: rate profiles, Magnus-integrated motion segments, track planning
    ``truth``     truth records (per track, per sample, per session)
    ``sensor``    :class:`SimulatedADIS16405`, the stateful sensor and bridge
    ``session``   paper-style and many-pose sessions, dropped frames, held-out motion
    ``variants``  the session variants (:data:`VARIANTS`)
    ``files``     file output (capture or dump, truth TOML) and ``benchtool simulate``
    ``pty``       live streaming on a pseudo-terminal and ``benchtool stream``
"""

from .quat import _q2R, _qconj, _qcumprod, _qexp, _qlog, _qmul
from .physics import (ACCEL_RANGE_G, BIAS_WANDER_TAU_S, CHUNK_SAMPLES, FIRMWARE, G0, GYRO_CLIP_FACTOR,
                      JITTER_US, LATENCY_US, MAG_DIP_DEG, MAG_FIELD_GAUSS, REFERENCE_TEMP_C, SUPPLY_NOISE_V,
                      SimErrors, TEMP_NOISE_C, TEMP_TAU_S, TRUTH_GRID_HZ)
from .hand import _Motion
from .truth import SampleTruth, SimTruth, TrackTruth
from .sensor import SimulatedADIS16405
from .session import (HeldOut, SimSession, held_out_motion, queue_plan, session_plan, simulate_many_pose,
                      simulate_session)
from .variants import (DEFAULT_PROCEDURE, PAPER_PROCEDURE, SMPL_PRD_RATES, VARIANTS, base_tracks, procedure_tracks,
                       simulate_variant, variant_kwargs, variant_unit)
from .files import cli_simulate, write_simulated
from .pty import PtySimulator, cli_stream

__all__ = [
    'ACCEL_RANGE_G', 'BIAS_WANDER_TAU_S', 'CHUNK_SAMPLES', 'DEFAULT_PROCEDURE', 'FIRMWARE', 'G0', 'GYRO_CLIP_FACTOR',
    'HeldOut', 'JITTER_US', 'LATENCY_US', 'MAG_DIP_DEG', 'MAG_FIELD_GAUSS', 'PAPER_PROCEDURE', 'PtySimulator',
    'REFERENCE_TEMP_C', 'SMPL_PRD_RATES', 'SUPPLY_NOISE_V', 'SampleTruth', 'SimErrors', 'SimSession',
    'SimTruth', 'SimulatedADIS16405', 'TEMP_NOISE_C', 'TEMP_TAU_S', 'TRUTH_GRID_HZ', 'TrackTruth',
    'VARIANTS', 'base_tracks', 'cli_simulate', 'cli_stream', 'held_out_motion', 'procedure_tracks', 'queue_plan',
    'session_plan',
    'simulate_many_pose', 'simulate_session', 'simulate_variant', 'variant_kwargs', 'variant_unit',
    'write_simulated'
]
