"""Data types shared by the fit methods: the error model, FitData (what a fit reads) and FitResult.

Error model (the profile's convention, docs/architecture.md)::

    w_meas = (I + diag(scale) + cross) w_true + bias        (deg/s)
    w_true = K^-1 (w_meas - bias),   K = I + diag(scale) + cross

``cross[i][j]`` is the sensitivity of axis i to true rate about axis j (zero diagonal; the paper's
M1, M2). The 12 parameters are ordered ``bias x y z, scale x y z, cross xy xz yx yz zx zy``.

FitData (:meth:`FitData.from_batch`, its stages in :mod:`benchtool.fit.prepare`) turns a SampleBatch
and its Segments into what the methods need: the static capture's gyro mean and noise (per-sample
sigma and white-noise density, from the capture itself), every rest's mean vectors with their
sigmas and its Wahba attitude, and per track the samples to integrate plus the reference relative
rotation between its rests, with the track checks applied.

Integration window of a track: from the last sample of the rest before to the first sample of
the rest after. The reference attitude at a rest is that of its mean vectors; the rests are still
(the detector keeps them clear of the motion), so the attitude at their end (start) is their
mean attitude, and each gyro sample is used once: the rests' for the bias residuals, the
motion's for the track residual.

Reference sensors
    A real magnetometer carries hard and soft iron (the simulated ADIS16405: up to 30 mgauss and
    2 %), which turn headings by degrees; the accelerometer a bias (up to 20 mg: a degree of tilt).
    Both are calibrated from the session itself: the field samples of the whole session (static
    and tracks) by an ellipsoid fit, the accelerometer bias from the rests (|g| = 1 and the same dip
    everywhere). In a paper-style session (4 poses) what remains (accelerometer scale and
    misalignment, ~0.2 deg of tilt per rest) the session cannot separate from the gyro's own errors;
    it enters as an allowance in the reference covariance (:data:`ACCEL_SYS_SIGMA_G`).
    With many poses (a many-pose session: every motion between two consecutive rests is a track)
    the accelerometer's scale (from :data:`ACCEL_SCALE_MIN_POSES` distinct poses) and symmetric
    misalignment (from :data:`ACCEL_FULL_MIN_POSES`) are calibrated too by the constant-|g|
    constraint, jointly with the constant dip and the field's rotation into the accelerometer
    frame when there is a magnetometer (:func:`benchtool.fit.reference.accel_calibration_from_rests`);
    the allowance is then the calibration's own residual. The gyro is then calibrated in the
    calibrated accelerometer's frame (as imu_tk does): the antisymmetric part of the
    accelerometer's misalignment, a rotation no static test observes, is common to both.
    Without a magnetometer (|B| below :data:`MIN_FIELD_GAUSS`: an imported recording without one
    reads zeros) or where the field is disturbed a track is gravity only (2 equations).
    The ellipsoid is one field's: a track whose rests are off the session's one field (a magnet
    near the bench for a while, or left there: :func:`benchtool.fit.prepare.field_changes`) is
    left out of it, goes gravity only and its rests' dip leaves the accelerometer's calibration;
    where a magnet stays, the one field is the longer part's, and a note says where it changed.

Track checks (a reason on rejection): "saturation: gyro reached ±300 °/s (N samples)",
"dropped samples: N in the track" (seq gaps, or a timestamp step much longer than the sample
period), "no rest at start" / "no rest at end", "|g| = ... at the ... rest" (not still, or the
accelerometer is off). Flags (kept): "magnetic disturbance (...): gravity only" (field magnitude or
dip differ between the track's rests, or from the session's one field: the heading is not trusted,
only the tilt is used), "too
small a rotation (X°): does not inform the scale factors" (the paper's condition; the track is kept
because it still informs the bias and, for a non-commuting path, the cross-coupling).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import BenchtoolError
from .. import attitude as att
from .. import so3
from . import reference as refcal
from ..batch import SampleBatch
from ..segment import Segments
from .. import sensors

PARAM_NAMES = ("bias_x", "bias_y", "bias_z", "scale_x", "scale_y", "scale_z",
               "cross_xy", "cross_xz", "cross_yx", "cross_yz", "cross_zx", "cross_zy")
CROSS_IDX = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))
AXES = "xyz"
# Allowance (g, per axis, at each rest) for what the session cannot calibrate in the accelerometer
# after its bias: a device fact, its SensorModel's accel_sys_sigma_g (the ADIS16405's: scale
# (+-0.5 %) and misalignment (+-0.2 deg) errors of datasheet size tilt the gravity direction by
# ~0.1-0.2 deg depending on the orientation, 0.0025 g, sized by Monte Carlo on the simulated unit,
# tests/test_fit.py); 0 for an accelerometer calibrated beforehand.
ACCEL_SYS_SIGMA_G = sensors.default().accel_sys_sigma_g
# the part of it that the accelerometer's misalignment (+-0.2 deg) makes: what remains after a
# bias-and-scale calibration (too few poses for the misalignment)
ACCEL_MISALIGN_SIGMA_G = sensors.default().accel_misalign_sigma_g
# An imported IMU (no datasheet here) or a model that gives none: wide. A consumer MEMS
# accelerometer's +-1-3 % scale and +-1 deg (2 % cross-axis) misalignment tilt the gravity direction
# at a rest by up to ~1 deg, 0.02 g; its calibration from many poses then measures its own (the
# |g| scatter), as for any unit.
ACCEL_SYS_SIGMA_WIDE_G = 0.02
ACCEL_MISALIGN_SIGMA_WIDE_G = 0.02
WIDE_SOURCE = "wide: imported IMU, no datasheet"


def accel_allowance(sensor) -> tuple[float, float, str]:
    """(allowance g, misalignment's share g, where they come from) for a batch's sensor model:
    the model's own figures, or the wide ones for an imported recording (``sensor`` None) or a
    model that describes none. Never the ADIS16405's for another IMU."""
    sys_g = getattr(sensor, "accel_sys_sigma_g", None) if sensor is not None else None
    mis_g = getattr(sensor, "accel_misalign_sigma_g", None) if sensor is not None else None
    if sys_g is None or mis_g is None:
        return ACCEL_SYS_SIGMA_WIDE_G, ACCEL_MISALIGN_SIGMA_WIDE_G, (
            WIDE_SOURCE if sensor is None else f"wide: the {sensor.name}'s description gives none")
    return float(sys_g), float(mis_g), f"{sensor.name} datasheet-sized"
# what the reference calibration found when the field changed and neither part of the session
# calibrates the magnetometer (every track gravity only): its note and the fit's refusal say it so
NO_ONE_FIELD = "the field changed and no one field holds enough tracks to calibrate the magnetometer"
MIN_FIELD_GAUSS = 0.05  # below this the magnetometer is taken as absent (the Earth's field is 0.25-0.65 gauss)
# distinct rest orientations needed to calibrate the accelerometer's scale (6 parameters with the
# bias) and its symmetric misalignment too (9); fewer: the bias only (a paper-style session has 4)
ACCEL_SCALE_MIN_POSES = 6
ACCEL_FULL_MIN_POSES = 9


def first_names(names, most: int = 4) -> str:
    """The first ``most`` of ``names`` (an iterable: a dict's keys), and how many more."""
    k = list(names)
    return ", ".join(k[:most]) + (f" and {len(k) - most} more" if len(k) > most else "")


# --- the model -------------------------------------------------------------------------------------


def k_matrix(scale, cross) -> np.ndarray:
    """``K = I + diag(scale) + cross``: maps true rate to measured rate."""
    c = np.array(cross, float)
    np.fill_diagonal(c, 0.0)
    return np.eye(3) + np.diag(np.asarray(scale, float)) + c


def pack(bias, scale, cross) -> np.ndarray:
    c = np.asarray(cross, float)
    return np.concatenate([np.asarray(bias, float), np.asarray(scale, float), [c[i, j] for i, j in CROSS_IDX]])


def unpack(theta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    th = np.asarray(theta, float)
    cross = np.zeros((3, 3))
    for k, (i, j) in enumerate(CROSS_IDX):
        cross[i, j] = th[6 + k]
    return th[:3].copy(), th[3:6].copy(), cross


def theta_to_k(theta) -> tuple[np.ndarray, np.ndarray]:
    """(K, bias_dps) of a parameter vector."""
    b, s, c = unpack(theta)
    return k_matrix(s, c), b


# columns of d/d(b, K row-major) that the 12 parameters select
KCOLS = np.array([0, 1, 2, 3 + 0, 3 + 4, 3 + 8] + [3 + 3 * i + j for i, j in CROSS_IDX])


def correct(w_dps: np.ndarray, bias, scale, cross) -> np.ndarray:
    """Corrected rates ``K^-1 (w - bias)`` (N, 3)."""
    K = k_matrix(scale, cross)
    return np.linalg.solve(K, (np.asarray(w_dps, float) - np.asarray(bias, float)).T).T


# --- noise estimates -------------------------------------------------------------------------------


def _std(x: np.ndarray) -> np.ndarray:
    """Per-column sample standard deviation (one pass, offset-centred for precision)."""
    x = np.asarray(x, float)
    n = x.shape[0]
    y = x - x[0]
    s1 = np.einsum("ij->j", y)
    s2 = np.einsum("ij,ij->j", y, y)
    return np.sqrt(np.maximum(s2 - s1 * s1 / n, 0.0) / max(1, n - 1))


def noise_density(x: np.ndarray, fs: float, tau_s: float = 0.1) -> np.ndarray:
    """White-noise density (unit/sqrt(Hz)) per column from the Allan variance at ``tau_s``:
    ``N = sqrt(AVAR(tau) tau)``. Insensitive to slow drift; equals ``sigma sqrt(dt)`` for white noise."""
    x = np.asarray(x, float)
    B = max(2, int(round(tau_s * fs)))
    nb = x.shape[0] // B
    if nb < 3:
        return x.std(axis=0, ddof=1) / math.sqrt(fs)
    m = x[: nb * B].reshape(nb, B, -1).mean(axis=1)
    avar = 0.5 * np.mean(np.diff(m, axis=0) ** 2, axis=0)
    return np.sqrt(avar * B / fs)


def measured_bias_instability_dps(gyro_dps: np.ndarray, fs: float, min_clusters: int = 8) -> tuple[float, str]:
    """(instability °/s, how it was found) from a static capture: the minimum over the axes' RMS of
    the (non-overlapping) Allan deviation at octave-spaced cluster times with at least
    ``min_clusters`` clusters. A capture too short for the curve to flatten (the deviation still
    falls as 1/sqrt(tau) at the longest tau) gives that last value: an upper bound, so the allowance
    stays on the safe side. (0, "none: ...") when the capture holds fewer than 8 clusters of 0.1 s."""
    x = np.asarray(gyro_dps, float)
    n = x.shape[0]
    B = max(1, int(round(0.1 * fs)))
    best, tau_best, last_ratio = math.inf, float("nan"), 0.0
    prev = None
    while n // B >= min_clusters:
        nb = n // B
        m = x[: nb * B].reshape(nb, B, -1).mean(axis=1)
        adev = float(np.sqrt(np.mean(0.5 * np.mean(np.diff(m, axis=0) ** 2, axis=0))))
        if adev < best:
            best, tau_best = adev, B / fs
        if prev is not None:
            last_ratio = adev / prev
        prev = adev
        B *= 2
    if not math.isfinite(best):
        return 0.0, "none (the static capture is too short to measure it; bias sigma statistical only)"
    reached = 0.8 < last_ratio  # the curve stopped falling like white noise (1/sqrt(2) = 0.71 per octave)
    what = "minimum" if reached else "not reached, an upper bound: the value"
    return best, f"{best:.4g} °/s ({what} of the static capture's Allan deviation, at {tau_best:.3g} s)"


@dataclass
class NoiseStats:
    """Noise of the static capture, per axis: per-sample sigma and density (unit/sqrt(Hz))."""

    gyro_sigma_dps: np.ndarray
    gyro_density_dps_rthz: np.ndarray
    accel_sigma_g: np.ndarray
    accel_density_g_rthz: np.ndarray
    mag_sigma_gauss: np.ndarray
    mag_density_gauss_rthz: np.ndarray

    @property
    def arw_deg_rthr(self) -> np.ndarray:
        """Angle random walk (deg/sqrt(h)) = density (deg/s/sqrt(Hz)) x 60."""
        return self.gyro_density_dps_rthz * 60.0

    def to_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in self.__dict__.items()} | {"arw_deg_rthr": self.arw_deg_rthr.tolist()}


# --- fit input -------------------------------------------------------------------------------------


@dataclass
class RestData:
    """A still interval: mean vectors, their sigmas (from the static noise densities and the
    rest's duration) and its Wahba attitude."""

    name: str
    sl: slice
    n: int
    duration_s: float
    t_mid_s: float
    gyro_mean_dps: np.ndarray
    gyro_sigma_mean_dps: np.ndarray  # per axis
    accel_mean_g: np.ndarray
    accel_sigma_mean_g: float  # per axis (mean of the axes)
    mag_mean_gauss: np.ndarray
    mag_sigma_mean_gauss: float
    temp_c: float
    attitude: att.RestAttitude
    accel_noise_sigma_g: float = 0.0  # noise part of accel_sigma_mean_g (the rest: the systematic allowance)
    orientation: int = -1  # rests with the same id were taken in the same orientation


@dataclass
class StaticData:
    sl: slice
    n: int
    duration_s: float
    t_mid_s: float
    gyro_mean_dps: np.ndarray
    gyro_sigma_mean_dps: np.ndarray
    temp_c: float
    attitude: att.RestAttitude | None = None


@dataclass
class TrackData:
    """One track as the fit sees it: the samples to integrate, the reference, the checks."""

    name: str
    used: bool
    reason: str  # why not used ("" when used)
    flags: list  # non-fatal conditions (gravity only, small rotation, notes)
    gravity_only: bool
    t_s: np.ndarray | None  # integration window (rest end -> next rest start)
    gyro_dps: np.ndarray | None
    rest_before: RestData | None
    rest_after: RestData | None
    duration_s: float
    dR_ref: np.ndarray | None  # reference rotation from the rest before to the rest after (body)
    ref_cov: np.ndarray | None  # (3, 3) rad^2, body frame at the end
    rotation_deg: float  # bias-corrected gyro rotation angle (static bias, no scale)
    n_saturated: int = 0
    n_dropped: int = 0
    _pre: so3.Preintegrated | None = field(default=None, repr=False)
    accel_g: np.ndarray | None = field(default=None, repr=False)  # the window's raw accelerometer samples
    magnetic: str | None = None  # why its rests' field is not trusted (a disturbance; None: no magnetometer or none)

    def specific_force_blocks(self, block: int, accel_cal=None) -> np.ndarray:
        """Per pre-integration block the time integral of the specific force (g s), (nb, 3): the
        trapezoid over each step, summed like :func:`benchtool.so3.preintegrate` sums the
        rates (for the g-sensitivity term). ``accel_cal``: an AccelCalibration to apply first."""
        a = self.accel_g if accel_cal is None else accel_cal.apply(self.accel_g)
        t = np.asarray(self.t_s, float)
        m = t.shape[0] - 1
        nb = -(-m // block)
        steps = np.zeros((nb * block, 3))
        steps[:m] = 0.5 * (a[:-1] + a[1:]) * np.diff(t)[:, None]
        return steps.reshape(nb, block, 3).sum(axis=1)

    def pre(self, block: int) -> so3.Preintegrated:
        if self._pre is None or self._pre.block != block:
            self._pre = so3.preintegrate(self.t_s, self.gyro_dps, block)
        return self._pre


@dataclass
class FitData:
    """Everything a fit method reads (built by :meth:`from_batch`)."""

    static: StaticData
    rests: list  # [RestData]: every distinct rest (bias residuals)
    tracks: list  # [TrackData]
    noise: NoiseStats
    temperature_c: float
    sample_rate_hz: float
    gyro_range_dps: float
    bias_instability_dps: float = sensors.default().bias_stability_dps
    notes: list = field(default_factory=list)
    calibration: dict = field(default_factory=dict)  # reference self-calibration (mag, accel bias)
    accel_sys_sigma_g: float = 0.0
    accel_cal: refcal.AccelCalibration | None = None  # scale/misalignment calibration (many poses), else None
    mag_cal: refcal.MagCalibration | None = None  # hard/soft iron when the self-calibration succeeded
    n_poses: int = 0  # distinct rest orientations
    # where bias_instability_dps comes from: the ADIS16405's datasheet, measured (imported recording), given
    bias_instability_source: str = ""
    accel_allowance_source: str = ""  # where accel_sys_sigma_g comes from (a device fact, measured, given)
    # of accel_sys_sigma_g, what accel_cal's parameter covariance does not describe (None: all of it)
    accel_shared_sigma_g: float | None = None
    sensor: object = None  # the batch's SensorModel (None: an imported recording's other IMU)
    # the tracks whose rests are not in the session's one field (name -> why), gravity only
    # (:attr:`benchtool.fit.prepare.ReferenceCalibration.mag_disturbed`); all of them, with no
    # ``mag_cal``, when no one field holds enough tracks to calibrate the magnetometer
    mag_disturbed: dict = field(default_factory=dict)

    @property
    def used_tracks(self) -> list:
        return [t for t in self.tracks if t.used]

    @property
    def block(self) -> int:
        """Pre-integration block length: ~20 ms of samples (16 at 819 Hz), at most 64."""
        return int(min(64, max(1, round(0.02 * self.sample_rate_hz))))

    @classmethod
    def from_batch(cls, batch: SampleBatch, segments: Segments, *, min_rotation_deg: float = 10.0,
                   g_tol: float = 0.05, mag_rel_tol: float = 0.01, mag_dip_tol_deg: float = 0.5,
                   calibrate_mag: bool = True, calibrate_accel: bool = True,
                   accel_sys_sigma_g: float | None = None,
                   bias_instability_dps: float | None = None,
                   accel_model: str = "auto") -> "FitData":
        """Build the fit input. ``calibrate_mag``: hard and soft iron from an ellipsoid fit to the
        session's field samples; ``calibrate_accel``: accelerometer calibration from the rests.
        ``accel_model``: "auto" (default): with at least :data:`ACCEL_SCALE_MIN_POSES` distinct
        poses the accelerometer's bias and scale, and from :data:`ACCEL_FULL_MIN_POSES` its
        symmetric misalignment too, by the constant-|g| constraint (with a magnetometer jointly with
        the constant dip and the field's rotation into the accelerometer frame:
        :func:`benchtool.fit.reference.accel_calibration_from_rests`); with fewer poses (a paper-style
        session: 4) the bias only (|g| = 1 and a constant dip, :func:`benchtool.fit.reference.accel_bias_from_rests`);
        "bias": the bias only, whatever the poses. ``accel_sys_sigma_g``: per-axis allowance for
        the accelerometer's remaining systematic errors at each rest (scale, misalignment, residual
        bias), added to the noise of its mean (default :data:`ACCEL_SYS_SIGMA_G` after a bias-only
        calibration, the calibration's own residual allowance after a scale/misalignment one; 0 for
        a calibrated accelerometer). ``bias_instability_dps``: the gyro's in-run bias instability
        (added to the bias's sigma, half of it the in-session wander allowance); default: the
        ADIS16405's datasheet figure for an ADIS16405 capture, and for an imported recording
        (another IMU) its own, :func:`measured_bias_instability_dps` of the static capture (none
        when the capture is too short to show it): a device fact belongs to its device. A value
        given (the operator's datasheet figure for their IMU, ``replay --bias-instability``) is used
        as is; ``bias_instability_source`` says which of the three it was."""
        from . import prepare as stage

        if segments.static is None:
            raise BenchtoolError("no static capture: the bias and the noise need a still stretch at the "
                                 "target temperature")
        x = stage.session_arrays(batch, segments)
        noise, static = stage.static_statistics(x)
        bi, bi_source, bi_notes = stage.bias_instability(batch, x.gyro_dps[x.segments.static], x.fs,
                                                         bias_instability_dps)
        means = stage.rest_means(x, noise)
        refs = stage.calibrate_references(x, means, calibrate_mag=calibrate_mag, calibrate_accel=calibrate_accel,
                                          accel_model=accel_model, accel_sys_sigma_g=accel_sys_sigma_g,
                                          mag_rel_tol=mag_rel_tol, mag_dip_tol_deg=mag_dip_tol_deg)
        all_rests = stage.rest_data(x, noise, means, refs)
        rest_of = {r.name: r for r in all_rests}
        static.attitude = rest_of["static"].attitude
        tracks = stage.track_data(x, rest_of, gyro_range_dps=batch.gyro_range_dps, have_mag=means.have_mag,
                                  g_tol=g_tol, mag_rel_tol=mag_rel_tol, mag_dip_tol_deg=mag_dip_tol_deg,
                                  mag_disturbed=refs.mag_disturbed)
        fd = cls(static, [r for r in all_rests if r.name != "static"], tracks, noise, float(x.segments.temperature_c),
                 float(x.fs), float(batch.gyro_range_dps), float(bi), list(x.segments.notes) + bi_notes + refs.notes)
        fd.bias_instability_source = bi_source
        fd.sensor = getattr(batch, "sensor", None)
        stage.check_rotations(fd, static.gyro_mean_dps, min_rotation_deg)
        fd.calibration = refs.report
        fd.accel_sys_sigma_g = refs.accel_sys_sigma_g
        fd.accel_shared_sigma_g = refs.accel_shared_sigma_g
        fd.accel_allowance_source = refs.allowance_source
        fd.accel_cal = refs.accel_cal
        fd.mag_cal = refs.mag_cal
        fd.mag_disturbed = dict(refs.mag_disturbed)
        fd.n_poses = refs.n_poses
        return fd

    def bias_groups(self) -> list:
        """Disjoint gyro intervals for the bias residuals: the static capture and every rest, merged
        where they overlap: [(name, mean_dps, sigma_mean_dps, duration_s)]."""
        items = [("static", self.static.sl, self.static.duration_s)] + [(r.name, r.sl, r.duration_s) for r in self.rests]
        items.sort(key=lambda x: x[1].start)
        groups: list[list] = []
        for name, sl, dur in items:
            if groups and sl.start < groups[-1][1].stop:
                g0 = groups[-1]
                g0[1] = slice(g0[1].start, max(g0[1].stop, sl.stop))
                g0[0] = g0[0] + "+" + name
            else:
                groups.append([name, sl, dur])
        return groups


# --- fit output ------------------------------------------------------------------------------------


@dataclass
class TrackResult:
    name: str
    used: bool
    reason: str
    gravity_only: bool
    rotation_deg: float
    duration_s: float
    residual_before_deg: float
    residual_after_deg: float
    flags: list = field(default_factory=list)

    @property
    def drift_before_dpm(self) -> float:
        return drift_dpm(self.residual_before_deg, self.duration_s)

    @property
    def drift_after_dpm(self) -> float:
        return drift_dpm(self.residual_after_deg, self.duration_s)

    def to_dict(self) -> dict:
        return {"name": self.name, "used": bool(self.used), "reason": self.reason,
                "gravity_only": bool(self.gravity_only), "rotation_deg": _f(self.rotation_deg),
                "duration_s": _f(self.duration_s), "residual_before_deg": _f(self.residual_before_deg),
                "residual_after_deg": _f(self.residual_after_deg), "drift_before_dpm": _f(self.drift_before_dpm),
                "drift_after_dpm": _f(self.drift_after_dpm), "flags": list(self.flags)}


def drift_dpm(residual_deg: float, duration_s: float) -> float:
    """A track's attitude residual per minute of the track (°/min; NaN without a duration)."""
    return residual_deg / duration_s * 60.0 if duration_s > 0 else float("nan")


def _f(x) -> float:
    return float(x)


@dataclass
class FitResult:
    """A calibration: parameters in the profile convention, their 1-sigma, and the track report."""

    method: str
    bias_dps: np.ndarray
    bias_sigma_dps: np.ndarray
    scale: np.ndarray
    scale_sigma: np.ndarray
    cross: np.ndarray
    cross_sigma: np.ndarray
    covariance: np.ndarray  # (12, 12), order PARAM_NAMES
    tracks: list  # [TrackResult]
    temperature_c: float
    chi2: float
    dof: int
    elapsed_s: float
    notes: list = field(default_factory=list)
    iterations: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def tracks_used(self) -> int:
        return sum(1 for t in self.tracks if t.used)

    @property
    def theta(self) -> np.ndarray:
        return pack(self.bias_dps, self.scale, self.cross)

    @property
    def K(self) -> np.ndarray:
        return k_matrix(self.scale, self.cross)

    @property
    def residual_before_deg(self) -> float:
        v = [t.residual_before_deg for t in self.tracks if t.used]
        return float(np.sqrt(np.mean(np.square(v)))) if v else float("nan")

    @property
    def residual_after_deg(self) -> float:
        v = [t.residual_after_deg for t in self.tracks if t.used]
        return float(np.sqrt(np.mean(np.square(v)))) if v else float("nan")

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")

    def correct(self, w_dps: np.ndarray) -> np.ndarray:
        return correct(w_dps, self.bias_dps, self.scale, self.cross)

    def to_dict(self) -> dict:
        L = lambda x: np.asarray(x, float).tolist()  # noqa: E731
        return {
            "method": self.method,
            "bias_dps": L(self.bias_dps), "bias_sigma_dps": L(self.bias_sigma_dps),
            "scale": L(self.scale), "scale_sigma": L(self.scale_sigma),
            "cross": L(self.cross), "cross_sigma": L(self.cross_sigma),
            "covariance": L(self.covariance), "parameters": list(PARAM_NAMES),
            "tracks": [t.to_dict() for t in self.tracks], "tracks_used": self.tracks_used,
            "residual_before_deg": self.residual_before_deg, "residual_after_deg": self.residual_after_deg,
            "temperature_c": float(self.temperature_c), "chi2": float(self.chi2), "dof": int(self.dof),
            "reduced_chi2": float(self.reduced_chi2), "elapsed_s": float(self.elapsed_s),
            "iterations": int(self.iterations), "notes": list(self.notes),
            **({"extra": _plain(self.extra)} if self.extra else {}),
        }


def _plain(x):
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def sigmas_from_cov(cov: np.ndarray):
    """(bias_sigma, scale_sigma, cross_sigma 3x3) from a 12x12 covariance."""
    sd = np.sqrt(np.maximum(np.diag(cov), 0.0)) if np.all(np.isfinite(cov)) else np.full(12, np.nan)
    cs = np.zeros((3, 3))
    for k, (i, j) in enumerate(CROSS_IDX):
        cs[i, j] = sd[6 + k]
    return sd[:3].copy(), sd[3:6].copy(), cs


def rotations(data: FitData, tracks: list, K: np.ndarray, b_dps: np.ndarray) -> np.ndarray:
    """Integrated rotations (n, 3, 3) of tracks for the correction (K, b), in one batched tree."""
    if not tracks:
        return np.zeros((0, 3, 3))
    pres = [t.pre(data.block) for t in tracks]
    L = max(p.n_blocks for p in pres)
    stk = lambda f, d: np.stack([np.concatenate([getattr(p, f), np.zeros((L - p.n_blocks,) + d)]) for p in pres])  # noqa: E731
    phi = so3.block_rotvecs(stk("A", (3,)), stk("T", ()), stk("C", (3,)), stk("D", (3,)), K, np.radians(b_dps))
    return so3.compose_increments(phi)


def residual_angle_deg(tr: TrackData, R: np.ndarray) -> float:
    """Residual angle (deg) of a track whose integrated rotation is R: the angle of
    ``dR_ref^T R`` (full attitude) or between the predicted and the measured end gravity
    (gravity only)."""
    if tr.gravity_only:
        ga = tr.rest_before.attitude.gravity_body
        gb = tr.rest_after.attitude.gravity_body
        p = R.T @ ga
        return math.degrees(math.atan2(np.linalg.norm(np.cross(gb, p)), float(gb @ p)))
    return float(so3.angle_deg(tr.dR_ref.T @ R))



def track_results(data: FitData, Rc: dict, Rraw: dict, used, reason) -> list:
    """The per-track report of a fit: for each track of ``data``, its :class:`TrackResult` from the
    integrated rotations by name (``Rc`` calibrated, ``Rraw`` raw rates; a track in neither gets
    NaN angles and its own reason); ``used(tr)`` and ``reason(tr)`` say whether the fit used it and why not."""
    nan = float("nan")
    out = []
    for tr in data.tracks:
        if tr.name not in Rc:
            out.append(TrackResult(tr.name, False, tr.reason, tr.gravity_only, nan, nan, nan, nan, list(tr.flags)))
            continue
        out.append(TrackResult(tr.name, used(tr), reason(tr), tr.gravity_only, float(so3.angle_deg(Rc[tr.name])),
                               tr.duration_s, residual_angle_deg(tr, Rraw[tr.name]),
                               residual_angle_deg(tr, Rc[tr.name]), list(tr.flags)))
    return out

# --- g-sensitivity excitation ----------------------------------------------------------------------

G_SENS_MIN_POSES = 6
G_SENS_MIN_COVERAGE = 0.05
G_SENS_DYNAMIC_G = 4.0  # the paper's condition for a dynamic test


def g_sensitivity_excitation(data: FitData) -> dict:
    """Whether the session determines the gyro's g-sensitivity ``G`` (9 parameters).

    Statically, every rest reads ``b + G a_rest``: G is determined by the rests' biases when the
    gravity directions of at least :data:`G_SENS_MIN_POSES` distinct orientations span all three
    axes (the smallest eigenvalue of the scatter of the unit gravity directions, one per
    orientation, at least :data:`G_SENS_MIN_COVERAGE`; six faces give 1/3, a plane 0). Dynamically,
    the paper asks for at least 4 g of specific force during the tracks. Either is enough."""
    rests = [data.static.attitude] if data.static.attitude is not None else []
    orient = {}
    for r in data.rests:
        orient.setdefault(r.orientation, r.attitude)
    dirs = [so3._unit(np.asarray(a.accel_mean_g, float)) for a in orient.values()]
    if not dirs and rests:
        dirs = [so3._unit(np.asarray(rests[0].accel_mean_g, float))]
    D = np.array(dirs) if dirs else np.zeros((0, 3))
    n = D.shape[0]
    cov = (D.T @ D / n - np.outer(D.mean(axis=0), D.mean(axis=0))) if n else np.zeros((3, 3))
    coverage = float(np.linalg.eigvalsh(cov)[0]) if n else 0.0
    amax = 0.0
    for tr in data.used_tracks:
        if tr.accel_g is not None and len(tr.accel_g):
            amax = max(amax, float(np.linalg.norm(tr.accel_g, axis=1).max()))
    static_ok = n >= G_SENS_MIN_POSES and coverage >= G_SENS_MIN_COVERAGE
    dynamic_ok = amax >= G_SENS_DYNAMIC_G
    if static_ok or dynamic_ok:
        reason = (f"{n} orientations, gravity-direction coverage {coverage:.3f}" if static_ok
                  else f"tracks reach {amax:.1f} g")
    else:
        reason = (f"the data do not excite it: {n} distinct orientation(s) with gravity-direction coverage "
                  f"{coverage:.3f} (needs >= {G_SENS_MIN_POSES} and >= {G_SENS_MIN_COVERAGE}), and the tracks "
                  f"reach {amax:.1f} g (the paper's dynamic condition: >= {G_SENS_DYNAMIC_G:g} g)")
    return {"excited": bool(static_ok or dynamic_ok), "reason": reason, "orientations": n,
            "coverage": coverage, "max_specific_force_g": amax, "static": bool(static_ok), "dynamic": bool(dynamic_ok)}


# --- which parameters the prior set ----------------------------------------------------------------

PRIOR_SET_FRACTION = 0.5


def prior_set_names(fit: FitResult, threshold: float = PRIOR_SET_FRACTION) -> list:
    """Names of the parameters set by the prior rather than the data: those with more than
    ``threshold`` (one half) of their information from the prior (``fit.extra["prior_fraction"]``),
    in parameter order. Empty for a fit without a prior (or the paper's method)."""
    pf = (fit.extra or {}).get("prior_fraction") or {}
    return [n for n, f in pf.items() if f is not None and float(f) > threshold]


def sigma_data(fit: FitResult, name: str) -> float:
    """The data-alone sigma of parameter ``name`` (``fit.extra["sigma_data"]``); the fit's own sigma
    when the fit has none (no prior: the two are the same)."""
    sd = (fit.extra or {}).get("sigma_data") or {}
    if name in sd:
        return float(sd[name])
    k = PARAM_NAMES.index(name)
    return float(np.sqrt(max(float(fit.covariance[k, k]), 0.0)))

