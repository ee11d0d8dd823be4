"""``benchtool export SERIAL --format F [--out FILE]``: a unit's profile in another tool's format.

Our convention (the profile, docs/architecture.md), °/s, g and gauss::

    gyro   w_meas = K w + b + G a         K = I + diag(scale) + cross, b = gyro.bias_dps,
                                          G = gyro.g_sensitivity_dps_per_g (°/s per g; optional)
    accel  a_meas = M_a a + b_a           M_a = I + diag(accel.scale) + accel.cross (symmetric), b_a = accel.bias_g
    mag    m_cal  = S (m_meas - h)        S = mag.soft_iron, h = mag.hard_iron_gauss [then R = mag.rotation]

    benchtool apply: w = K^-1 (w_meas - b - G a_cal),  a_cal = M_a^-1 (a_meas - b_a)

Each format below writes what it can hold of this, in its own units and convention (the formula is
in the file's comment and in docs/ecosystems/); what it cannot hold is named on stderr and in the
file (for formats without comments, in the place the format has for text). SI: rad/s = °/s · π/180,
m/s² = g · 9.80665, mGauss = gauss · 1000.

``kalibr``   imu.yaml: rostopic, update_rate and the four noise figures (continuous time: rad/s/√Hz,
             rad/s²/√Hz, m/s²/√Hz, m/s³/√Hz, all > 0, from the static part of a capture), plus the
             intrinsics in Kalibr's ``scale-misalignment`` model: ``w_meas = M C_gyro_i w + A a + b``
             with M lower triangular (``K = M C_gyro_i``, an LQ factorisation), A = G π/180 / 9.80665
             (rad/s per m/s²), ``a_meas = M_acc a + b``; Kalibr has no slot for the turn-on biases
             (it estimates them as random walks) nor for a magnetometer.
``px4``      QGroundControl parameter file (``1<TAB>1<TAB>NAME<TAB>VALUE<TAB>TYPE``): PX4 corrects
             ``gyro = raw - CAL_GYRO0_*OFF`` (rad/s), ``accel = (raw - CAL_ACC0_*OFF) ⊙ CAL_ACC0_*SCALE``
             (m/s²), ``mag = S (raw - CAL_MAG0_*OFF)`` (gauss) with S symmetric from ``*SCALE`` (diagonal)
             and ``XODIAG`` (xy), ``YODIAG`` (xz), ``ZODIAG`` (yz). No gyro scale or cross-coupling,
             no g-sensitivity, no accelerometer cross-coupling, no magnetometer rotation.
             Thermal model: ``TC_G0_*`` / ``TC_A0_*``: ``offset = sum_k X{k} (clamp(T) - TREF)^k`` (SI),
             subtracted with ``*OFF``; TREF = our reference, X1..3 = our coefficients, X0 = c0 - m(Ta).
``ardupilot`` Mission Planner ``.param`` (``NAME,VALUE``): ``gyro = raw - INS_GYROFFS_*`` (rad/s),
             ``accel = (raw - INS_ACCOFFS_*) ⊙ INS_ACCSCAL_*`` (m/s²), ``mag = D (raw + COMPASS_OFS_*)``
             (mGauss; the offset is *added*) with D symmetric from ``COMPASS_DIA_*`` and ``COMPASS_ODI_*``
             (X: xy, Y: xz, Z: yz). Same omissions as PX4. Thermal model: ``INS_TCAL1_*``:
             ``v -= P(Tc - r) - P(CALTEMP - r)``, r = (TMIN + TMAX)/2, P without a constant, x 1e-6;
             our polynomial re-centred at r (``recentre``), CALTEMP = the profile's temperature.
``imucal``   imucal's FerrarisCalibrationInfo JSON (format version 2.0.0, ``cal_type`` Ferraris):
             ``acc = R_a^-1 K_a^-1 (acc_raw - b_a)``, ``gyr = R_g^-1 K_g^-1 (gyr_raw - K_ga acc - b_g)``
             with input m/s² and °/s: ``K_g = diag(1 + scale)``, ``R_g = K_g^-1 K``, ``K_ga = G / 9.80665``,
             ``K_a = diag(M_a)``, ``R_a = K_a^-1 M_a``, ``b_a`` in m/s². No magnetometer (said in ``comment``).
``imu_tk``   two ``.calib`` files (``PREFIX_gyro.calib``, ``PREFIX_acc.calib``), each T (3×3), K (3×3), B (3)
             as imu_tk's CalibratedTriad writes them: ``x = T K (raw - B)``; raw and x in rad/s (gyro),
             m/s² (accel): ``T K = K^-1``, K = diag(K^-1), T unit-diagonal. No g-sensitivity. The comment
             follows the 21 numbers (imu_tk's reader takes the numbers first and stops there).
``ros``      ``angular_velocity_covariance`` / ``linear_acceleration_covariance`` of sensor_msgs/Imu,
             row-major 3×3, (rad/s)² and (m/s²)²: the sample covariance of the *calibrated* static part
             (``benchtool apply``'s rates, K^-1 Σ K^-T), i.e. the per-message noise at the recorded rate.
             The message carries no calibration: publish rates that ``benchtool apply`` (or the driver)
             corrected.
``mat``      MATLAB file (scipy ``savemat``): every profile matrix under our convention (``K_gyro``,
             ``bias_gyro_dps``, ... ``conventions``), with ``--capture CAPTURE`` the samples and their
             calibrated values (``gyro_dps`` = benchtool apply's rates).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import BenchtoolError
from .profiles import correct_accel, correct_rates, load_profile, sensitivity_matrix
from .safeio import atomic_write, output_target

G0 = 9.80665
D2R = math.pi / 180.0
FORMATS = ("kalibr", "px4", "ardupilot", "imucal", "imu_tk", "ros", "mat")
DEFAULT_NAMES = {"kalibr": "{s}-kalibr-imu.yaml", "px4": "{s}-px4.params", "ardupilot": "{s}-ardupilot.param",
                 "imucal": "{s}-imucal.json", "imu_tk": "{s}-imu_tk", "ros": "{s}-ros-imu.yaml", "mat": "{s}.mat"}
NEEDS_NOISE = ("kalibr", "ros")


# --- the profile's model -------------------------------------------------------------------------


@dataclass
class Model:
    """The profile's matrices, in °/s, g and gauss (see the module docstring)."""

    K: np.ndarray
    b_dps: np.ndarray
    G_dps_per_g: np.ndarray | None
    Ma: np.ndarray
    ba_g: np.ndarray
    accel_level: str | None
    S: np.ndarray | None
    h_gauss: np.ndarray | None
    R_mag: np.ndarray | None
    carried: dict = field(default_factory=dict)

    @classmethod
    def of(cls, p: dict) -> "Model":
        g = p["gyro"]
        G = g.get("g_sensitivity_dps_per_g")
        a = p.get("accel") if isinstance(p.get("accel"), dict) else None
        Ma = np.eye(3)
        ba = np.zeros(3)
        if a is not None:
            ba = np.asarray(a.get("bias_g", [0, 0, 0]), float)
            if "scale" in a:
                Ma = Ma + np.diag(np.asarray(a["scale"], float)) + np.asarray(a.get("cross", np.zeros((3, 3))), float)
        m = p.get("mag") if isinstance(p.get("mag"), dict) else None
        return cls(K=sensitivity_matrix(p), b_dps=np.asarray(g["bias_dps"], float),
                   G_dps_per_g=None if G is None else np.asarray(G, float), Ma=Ma, ba_g=ba,
                   accel_level=None if a is None else a.get("level"),
                   S=None if m is None else np.asarray(m["soft_iron"], float),
                   h_gauss=None if m is None else np.asarray(m["hard_iron_gauss"], float),
                   R_mag=None if m is None or "rotation" not in m else np.asarray(m["rotation"], float),
                   carried=dict(p.get("device_offsets", {}) or {}))

    @property
    def gyro_scale(self) -> np.ndarray:
        return np.diag(self.K) - 1.0

    @property
    def gyro_cross(self) -> np.ndarray:
        return self.K - np.diag(np.diag(self.K))

    @property
    def accel_cross(self) -> np.ndarray:
        return self.Ma - np.diag(np.diag(self.Ma))


def correct_mag(profile: dict, mag_gauss: np.ndarray) -> np.ndarray:
    """Calibrated magnetometer (N, 3) gauss from the profile's ``[mag]``: ``S (m - h)``, then the
    rotation into the accelerometer frame where the profile has one; unchanged without ``[mag]``."""
    m = np.asarray(mag_gauss, float)
    sec = profile.get("mag")
    if not isinstance(sec, dict):
        return m
    out = (m - np.asarray(sec["hard_iron_gauss"], float)) @ np.asarray(sec["soft_iron"], float).T
    if "rotation" in sec:
        out = out @ np.asarray(sec["rotation"], float).T
    return out


# --- what an export is ---------------------------------------------------------------------------


@dataclass
class Exported:
    files: dict  # Path -> text (str) or bytes
    omitted: list  # one line per part of the model the format cannot hold
    notes: list = field(default_factory=list)


def _ppm(x) -> str:
    return "[" + ", ".join(f"{v * 1e6:.0f}" for v in np.ravel(x)) + "] ppm"


def _max_ppm(x) -> str:
    return f"max |{np.abs(np.asarray(x)).max() * 1e6:.0f}| ppm"


def _header(p: dict, fmt: str, cm: str = "#") -> list:
    dev = p.get("device", {})
    return [f"{cm} benchtool export --format {fmt}: {dev.get('model')} serial {dev.get('serial')}, "
            f"profile created {p.get('created')} (benchtool {p.get('tool_version')}), "
            f"fit {p.get('fit', {}).get('method')}, at {_temp(p)}"]


def _temp(p: dict) -> str:
    t = p.get("conditions", {}).get("temperature_c")
    return f"{t:.2f} °C" if isinstance(t, (int, float)) and math.isfinite(t) else "temperature not measured"


def _omissions_common(m: Model, *, gyro_scale: bool, gyro_cross: bool, gsens: bool, accel_cross: bool,
                      accel_scale: bool = True, mag: bool = True, mag_rotation: bool = False,
                      mag_asym: bool = False, biases: bool = True) -> list:
    out = []
    if not biases:
        out.append(f"the turn-on biases: gyro {np.round(m.b_dps, 6).tolist()} °/s, accel {np.round(m.ba_g, 6).tolist()} g")
    if not gyro_scale and np.any(m.gyro_scale != 0):
        out.append(f"gyro scale-factor errors {_ppm(m.gyro_scale)} (the format has gyro offsets only)")
    if not gyro_cross and np.any(m.gyro_cross != 0):
        out.append(f"gyro cross-coupling ({_max_ppm(m.gyro_cross)})")
    if not gsens and m.G_dps_per_g is not None:
        out.append(f"gyro g-sensitivity (max |{np.abs(m.G_dps_per_g).max():.4g}| °/s/g)")
    if not accel_scale and np.any(np.diag(m.Ma) != 1):
        out.append(f"accelerometer scale errors {_ppm(np.diag(m.Ma) - 1)}")
    if not accel_cross and np.any(m.accel_cross != 0):
        out.append(f"accelerometer cross-coupling ({_max_ppm(m.accel_cross)})")
    if m.S is not None:
        if not mag:
            out.append("the magnetometer calibration (hard and soft iron): the format has no magnetometer")
        else:
            asym = 0.5 * (m.S - m.S.T)
            if not mag_asym and np.abs(asym).max() > 1e-12:
                out.append(f"the antisymmetric part of the soft-iron matrix (max |{np.abs(asym).max():.3g}|): "
                           "the format's soft iron is symmetric")
            if not mag_rotation and m.R_mag is not None:
                out.append("the magnetometer-to-accelerometer rotation (mag.rotation)")
    return out


def _not_fitted(m: Model, params: bool) -> list:
    """Comment lines on parts the profile has no value for (nothing is written for them in a
    parameter file, so the vehicle keeps its own; identity/zero in a full-model format)."""
    how = "not written (the vehicle keeps its own)" if params else "identity/zero written"
    out = []
    if m.accel_level is None:
        out.append(f"# The profile has no accelerometer calibration: accelerometer offsets and scales {how}.")
    elif m.accel_level == "bias":
        out.append(f"# The profile's accelerometer calibration is bias only (accel.level = bias): its scales {how}.")
    if m.S is None:
        out.append(f"# The profile has no magnetometer calibration: magnetometer parameters {how}.")
    return out


def _thermal_note(p: dict, what: str) -> list:
    th = p.get("gyro", {}).get("thermal")
    if th:
        return [f"the thermal model ({what}): not exported yet"]
    return []


# --- thermal models (px4, ardupilot) -------------------------------------------------------------

SI_PER_UNIT = {"gyro": D2R, "accel": G0}  # rad/s per °/s, m/s² per g
SI_UNIT = {"gyro": "rad/s", "accel": "m/s^2"}
AP_TCAL_SCALE = 1.0e6  # ArduPilot stores INS_TCAL1_* coefficients times 1e6 (AP_InertialSensor_tempcal SCALE_FACTOR)


def recentre(coeffs, d: float) -> np.ndarray:
    """Coefficients (3, n+1) of ``sum_k c_k x^k`` re-expressed in ``u = x - d`` (``x = u + d``):
    ``a_j = sum_{k>=j} c_k C(k, j) d^(k-j)`` (exact binomial expansion)."""
    c = np.asarray(coeffs, float)
    out = np.zeros_like(c)
    for k in range(c.shape[1]):
        for j in range(k + 1):
            out[:, j] += c[:, k] * math.comb(k, j) * d ** (k - j)
    return out


def _thermal_models(p: dict) -> dict:
    from .thermal import model

    return {q: m for q in ("gyro", "accel") if (m := model(p, q)) is not None}


def _thermal_omissions(p: dict, ms: dict) -> list:
    out = []
    for q, m in ms.items():
        out.append(f"the {q} thermal model's coefficient covariance ({q}.thermal.cov; the format holds no uncertainty)")
        if q == "gyro" and m.scale_tempco_per_c is not None:
            out.append(f"the gyro scale factor's temperature coefficient {_ppm(m.scale_tempco_per_c)}/°C "
                       "(the format's thermal model is an offset only)")
    return out


def px4_thermal_params(p: dict, ids: dict) -> tuple[dict, list]:
    """``TC_G0_*`` / ``TC_A0_*`` (and ``TC_*_ENABLE``) from the profile's thermal models, and the
    comment lines for ids that are unknown. PX4: offset(T) = sum_k X{k} (Tc - TREF)^k, Tc = T clamped
    to [TMIN, TMAX], subtracted from the raw reading with CAL_*0_*OFF. Ours: bias(T) = b + m(Tc) - m(Ta)
    (Ta the profile's temperature, clamped): TREF = the model's reference, X1..3 = its coefficients,
    X0 = c0 - m(Ta) (CAL_*0_*OFF keeps b), in SI."""
    out, lines = {}, []
    from .thermal import anchor_temp_c

    ta = anchor_temp_c(p)
    for q, m in _thermal_models(p).items():
        pre, en = ("TC_G0", "TC_G_ENABLE") if q == "gyro" else ("TC_A0", "TC_A_ENABLE")
        c = np.zeros((3, 4))
        c[:, : m.order + 1] = m.coeffs
        c[:, 0] -= m.bias(np.array([ta]))[0]
        c *= SI_PER_UNIT[q]
        out[en] = 1
        if q in ids:
            out[f"{pre}_ID"] = int(ids[q])
        else:
            lines.append(f"#   {pre}_ID: unknown here; set it to your sensor's device id (PX4 applies {pre}_* only "
                         "to the sensor whose id matches)")
        out[f"{pre}_TREF"] = float(m.reference_temp_c)
        out[f"{pre}_TMIN"] = float(m.t_min_c)
        out[f"{pre}_TMAX"] = float(m.t_max_c)
        for k in range(4):
            for i in range(3):
                out[f"{pre}_X{k}_{i}"] = float(c[i, k])
    return out, lines


def ardupilot_thermal_params(p: dict) -> tuple[dict, list, list]:
    """``INS_TCAL1_*`` and the calibration temperatures, comment lines, omissions. ArduPilot
    (AP_InertialSensor_tempcal): v -= P(Tc - r) - P(Ac - r), P(u) = (C1 u + C2 u^2 + C3 u^3) * 1e-6,
    Tc = T and Ac = INS_{GYR,ACC}1_CALTEMP clamped to [TMIN, TMAX], r = (TMIN + TMAX)/2 (one range
    per IMU). Ours: m(Tc) - m(Ta) with m re-centred at r: the constant term cancels in the difference;
    the offsets at Ta stay in INS_GYROFFS / INS_ACCOFFS, Ta goes in the CALTEMP parameters."""
    from .thermal import anchor_temp_c

    ms = _thermal_models(p)
    if not ms:
        return {}, [], []
    src = ms.get("gyro") or ms["accel"]
    tmin, tmax = src.t_min_c, src.t_max_c
    r = 0.5 * (tmin + tmax)
    if r <= 0:
        return {}, ["# No thermal model written: ArduPilot ignores INS_TCAL1_* when (TMIN + TMAX)/2 <= 0 °C."], \
            [f"the thermal model(s) ({tmin:.2f}..{tmax:.2f} °C): ArduPilot disables INS_TCAL1 when (TMIN + TMAX)/2 <= 0 °C"]
    out = {"INS_TCAL1_ENABLE": 1, "INS_TCAL1_TMIN": float(tmin), "INS_TCAL1_TMAX": float(tmax)}
    lines, omitted = [], []
    ta = anchor_temp_c(p)
    for q, key, cal in (("gyro", "GYR", "INS_GYR1_CALTEMP"), ("accel", "ACC", "INS_ACC1_CALTEMP")):
        m = ms.get(q)
        a = np.zeros((3, 4))
        if m is None:
            lines.append(f"# The profile has no {q} thermal model: INS_TCAL1_{key}* = 0 (no {q} compensation).")
        else:
            a[:, : m.order + 1] = recentre(m.coeffs, r - m.reference_temp_c) * SI_PER_UNIT[q] * AP_TCAL_SCALE
            out[cal] = float(ta)
            if (m.t_min_c, m.t_max_c) != (tmin, tmax):
                omitted.append(f"the {q} thermal model's own range {m.t_min_c:.2f}..{m.t_max_c:.2f} °C: ArduPilot has one "
                               f"range per IMU (INS_TCAL1_TMIN/TMAX = the gyro model's {tmin:.2f}..{tmax:.2f} °C), "
                               f"so the {q} correction is clamped there instead")
        for j in (1, 2, 3):
            for i, ax in enumerate("XYZ"):
                out[f"INS_TCAL1_{key}{j}_{ax}"] = float(a[i, j])
    return out, lines, omitted


# --- noise figures (kalibr, ros) -----------------------------------------------------------------


def _noise_capture(p: dict, given: str | None, fmt: str):
    from .capture import open_capture

    if given:
        return open_capture(given), str(given)
    path = p.get("capture", {}).get("path")
    if path and Path(path).exists():
        cap = open_capture(path)
        want = p.get("capture", {}).get("sha256")
        if want and cap.sha256() != want:
            raise BenchtoolError(f"--format {fmt} needs the noise of a static recording: the profile's capture {path} "
                                 "has changed since the fit; give --noise CAPTURE")
        return cap, str(path)
    raise BenchtoolError(f"--format {fmt} needs the noise figures of a static recording of the unit: the profile's "
                         f"capture {path or '(none recorded)'} is not there; give --noise CAPTURE")


def noise_of(p: dict, given: str | None, fmt: str) -> tuple[dict, "object"]:
    """The noise report (benchtool noise) of the static part, and that part's batch."""
    from .noise.report import imported_device, noise_report
    from .noise.static import static_part

    cap, src = _noise_capture(p, given, fmt)
    part, where, warns = static_part(cap)
    rep = noise_report(part, source=src, where=where, warnings=list(warns), info=cap.decoded.info,
                       imported=imported_device(cap))
    return rep, part


# --- the formats ---------------------------------------------------------------------------------


def lq(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``K = L Q`` with L lower triangular (positive diagonal) and Q a rotation (det K > 0)."""
    q, r = np.linalg.qr(K.T)
    s = np.sign(np.diag(r))
    s[s == 0] = 1.0
    L = (np.diag(s) @ r).T
    Q = (q @ np.diag(s)).T
    return L, Q


def _yaml_mat(M: np.ndarray, indent: str) -> list:
    return [f"{indent}- [{', '.join(repr(float(v)) for v in row)}]" for row in np.asarray(M)]


def export_kalibr(p: dict, m: Model, noise: dict, topic: str) -> tuple[str, list]:
    k = noise["kalibr"]
    for key in ("gyroscope_noise_density", "gyroscope_random_walk", "accelerometer_noise_density",
                "accelerometer_random_walk", "update_rate"):
        v = k.get(key)
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise BenchtoolError(f"--format kalibr: the static recording gives no positive {key} ({v}); "
                                 "record a longer static part (benchtool noise CAPTURE shows the figures)")
    L, Q = lq(m.K)
    A = (m.G_dps_per_g if m.G_dps_per_g is not None else np.zeros((3, 3))) * D2R / G0
    omitted = _omissions_common(m, gyro_scale=True, gyro_cross=True, gsens=True, accel_cross=True, mag=False,
                                biases=False) + _thermal_note(p, "Kalibr has no temperature model")
    lines = _header(p, "kalibr") + [
        "# Kalibr imu.yaml (kalibr_calibrate_imu_camera --imu ...): noise figures in continuous time, SI units,",
        f"# the largest of the three axes, from {noise.get('source')}: {noise.get('static_part')}.",
        f"# gyroscope_random_walk: {k['gyroscope_random_walk_source']}.",
        f"# accelerometer_random_walk: {k['accelerometer_random_walk_source']}.",
        "# Discrete time (Kalibr's own conversion): sigma_d = noise_density * sqrt(update_rate).",
        "# Intrinsics in Kalibr's scale-misalignment model (its results-imu layout):",
        "#   w_meas = M C_gyro_i w + A a + b_g   (rad/s; M lower triangular, C_gyro_i a rotation, A rad/s per m/s^2)",
        "#   a_meas = M_acc a + b_a              (m/s^2)",
        "#   benchtool: K = I + diag(scale) + cross = M C_gyro_i, A = G * pi/180 / 9.80665.",
        "#   accelerometers.M is our symmetric M_a (Kalibr fits a lower-triangular one; M^-1 is what matters).",
        *_not_fitted(m, False),
        "# Left out (Kalibr cannot hold them):",
        *[f"#   - {o}" for o in omitted],
        f"rostopic: {topic}",
        f"update_rate: {float(k['update_rate'])!r}  # Hz",
        f"gyroscope_noise_density: {float(k['gyroscope_noise_density'])!r}  # rad/s/sqrt(Hz)",
        f"gyroscope_random_walk: {float(k['gyroscope_random_walk'])!r}  # rad/s^2/sqrt(Hz)",
        f"accelerometer_noise_density: {float(k['accelerometer_noise_density'])!r}  # m/s^2/sqrt(Hz)",
        f"accelerometer_random_walk: {float(k['accelerometer_random_walk'])!r}  # m/s^3/sqrt(Hz)",
        "model: scale-misalignment",
        "gyroscopes:",
        "  M:", *_yaml_mat(L, "    "),
        "  A:", *_yaml_mat(A, "    "),
        "  C_gyro_i:", *_yaml_mat(Q, "    "),
        "accelerometers:",
        "  M:", *_yaml_mat(m.Ma, "    "),
        "",
    ]
    return "\n".join(lines), omitted


def _ids(p: dict) -> dict:
    """Device ids of the sensor, where the profile's capture is an imported autopilot log (its
    meta.json ``device_ids``: PX4's sensor_* device_id, ArduPilot's INS_GYR_ID ...), else {}."""
    ids = p.get("device", {}).get("device_ids")
    if isinstance(ids, dict):
        return dict(ids)
    path = p.get("capture", {}).get("path")
    if not path:
        return {}
    mp = Path(path) / "meta.json"
    try:
        meta = json.loads(mp.read_text("utf-8")) if mp.is_file() else {}
    except (OSError, ValueError):
        return {}
    ids = meta.get("device_ids") if isinstance(meta, dict) else None
    return {k: int(v) for k, v in ids.items() if isinstance(v, int)} if isinstance(ids, dict) else {}


def _flight_stack_values(m: Model):
    """What PX4 and ArduPilot both take, in their units: the gyro bias (rad/s), the accelerometer
    bias (m/s^2), its scale as a factor (1 / (1 + scale)) and the symmetric soft-iron matrix
    (None without a magnetometer calibration)."""
    Ss = None if m.S is None else 0.5 * (m.S + m.S.T)
    return m.b_dps * D2R, m.ba_g * G0, 1.0 / np.diag(m.Ma), Ss


def _per_axis(out: dict, *columns) -> None:
    """``out[name.format(axis)] = float(values[i])`` for the axes X, Y, Z in turn and, per axis, each
    ``(name, values)`` column in order (the parameter file's order)."""
    for i, ax in enumerate("XYZ"):
        for name, v in columns:
            out[name.format(ax)] = float(v[i])


def _off_diagonal(out: dict, names, Ss: np.ndarray) -> None:
    """The xy, xz and yz elements of the symmetric ``Ss`` under ``names``."""
    for name, (i, j) in zip(names, ((0, 1), (0, 2), (1, 2))):
        out[name] = float(Ss[i, j])


def _flight_stack_omissions(p: dict, m: Model, ms: dict) -> list:
    """What neither PX4 nor ArduPilot can hold: the gyro's scale, cross-coupling and g-sensitivity,
    the accelerometer's misalignment, and the thermal models' omissions."""
    return _omissions_common(m, gyro_scale=False, gyro_cross=False, gsens=False, accel_cross=False) \
        + _thermal_omissions(p, ms)


def px4_params(m: Model) -> dict:
    """PX4 parameter name -> value (float; ints for ids)."""
    out = {}
    b, ba, sc, Ss = _flight_stack_values(m)
    _per_axis(out, ("CAL_GYRO0_{}OFF", b))
    _per_axis(out, *([("CAL_ACC0_{}OFF", ba)] if m.accel_level is not None else []),
              *([("CAL_ACC0_{}SCALE", sc)] if m.accel_level in ("scale", "full") else []))
    if Ss is not None:
        _per_axis(out, ("CAL_MAG0_{}OFF", m.h_gauss), ("CAL_MAG0_{}SCALE", np.diag(Ss)))
        _off_diagonal(out, ("CAL_MAG0_XODIAG", "CAL_MAG0_YODIAG", "CAL_MAG0_ZODIAG"), Ss)
    return out


def export_px4(p: dict, m: Model) -> tuple[str, list]:
    params = px4_params(m)
    ids = _ids(p)
    ms = _thermal_models(p)
    omitted = _flight_stack_omissions(p, m, ms)
    id_lines = []
    for kind, name in (("gyro", "CAL_GYRO0_ID"), ("accel", "CAL_ACC0_ID"), ("mag", "CAL_MAG0_ID")):
        if kind in ids:
            params[name] = int(ids[kind])
        else:
            id_lines.append(f"#   {name}: unknown here; set it to your sensor's device id (PX4 applies CAL_*0_* "
                            "only to the sensor whose id matches)")
    tc, tc_lines = px4_thermal_params(p, ids)
    id_lines += tc_lines
    if ms:
        tc_doc = [
            "# Thermal compensation (src/modules/temperature_compensation; TC_G_ENABLE/TC_A_ENABLE take effect after a reboot):",
            "#   offset(T) = X0 + X1 dT + X2 dT^2 + X3 dT^3, dT = clamp(T, TMIN, TMAX) - TREF, per axis (_0 = x, _1 = y, _2 = z)",
            "#   gyro = raw - offset_TC_G0(T) - CAL_GYRO0_*OFF (rad/s); accel = (raw - offset_TC_A0(T) - CAL_ACC0_*OFF) .* SCALE (m/s^2)",
            "# From benchtool: bias(T) = bias + m(Tc) - m(Ta), m(T) = sum_k c_k (T - reference_temp_c)^k, Ta = the profile's "
            f"{_temp(p)} (clamped):",
            "#   TREF = reference_temp_c, TMIN/TMAX = t_min_c/t_max_c, X1..X3 = c_1..c_3, X0 = c_0 - m(Ta) (so the bias at Ta "
            "stays in CAL_*0_*OFF), times pi/180 (gyro) or 9.80665 (accel); orders above the model's are 0.",
        ] + [f"#   {q}: order {mm.order}, {mm.t_min_c:.2f}..{mm.t_max_c:.2f} °C" for q, mm in ms.items()] \
            + ([] if "accel" in ms else ["#   accelerometer: no thermal model in the profile, TC_A0_* not written."])
    else:
        tc_doc = ["# No thermal model in the profile: TC_G0_*/TC_A0_* are not written (set TC_G_ENABLE/TC_A_ENABLE to 0 "
                  "or calibrate them)."]
    lines = _header(p, "px4") + [
        "# PX4 parameters (QGroundControl parameter file: Vehicle-Id Component-Id Name Value Type; 9 = float, 6 = int32)",
        "# PX4's correction (src/lib/sensor_calibration), sensor frame, before the board rotation:",
        "#   gyro  = raw - CAL_GYRO0_{X,Y,Z}OFF                         rad/s",
        "#   accel = (raw - CAL_ACC0_{X,Y,Z}OFF) .* CAL_ACC0_{X,Y,Z}SCALE   m/s^2",
        "#   mag   = S (raw - CAL_MAG0_{X,Y,Z}OFF), S symmetric: diag *SCALE, XODIAG = xy, YODIAG = xz, ZODIAG = yz   gauss",
        "# From benchtool: OFF = bias (rad/s = dps*pi/180; m/s^2 = g*9.80665), ACC SCALE = 1/(1 + accel.scale), MAG = hard/soft iron.",
        "# The vehicle stores float32 (about 7 significant digits).",
    ] + tc_doc + _not_fitted(m, True) + (["# Device ids:"] + id_lines if id_lines else []) + [
        "# Left out (PX4 cannot hold them):",
        *([f"#   - {o}" for o in omitted] or ["#   (nothing)"]),
        "#",
        "# Vehicle-Id\tComponent-Id\tName\tValue\tType",
    ]
    params.update(tc)
    for k, v in params.items():
        lines.append(f"1\t1\t{k}\t{v}\t6" if isinstance(v, int) else f"1\t1\t{k}\t{v!r}\t9")
    return "\n".join(lines) + "\n", omitted


def ardupilot_params(m: Model) -> dict:
    out = {}
    b, ba, sc, Ss = _flight_stack_values(m)
    _per_axis(out, ("INS_GYROFFS_{}", b))
    if m.accel_level is not None:
        _per_axis(out, ("INS_ACCOFFS_{}", ba))
    if m.accel_level in ("scale", "full"):
        _per_axis(out, ("INS_ACCSCAL_{}", sc))
    if Ss is not None:
        _per_axis(out, ("COMPASS_OFS_{}", -m.h_gauss * 1000.0))  # milligauss
        _per_axis(out, ("COMPASS_DIA_{}", np.diag(Ss)))
        _off_diagonal(out, ("COMPASS_ODI_X", "COMPASS_ODI_Y", "COMPASS_ODI_Z"), Ss)
    return out


def export_ardupilot(p: dict, m: Model) -> tuple[str, list]:
    params = ardupilot_params(m)
    ids = _ids(p)
    ms = _thermal_models(p)
    tc, tc_lines, tc_omitted = ardupilot_thermal_params(p)
    omitted = _flight_stack_omissions(p, m, ms) + tc_omitted
    if tc:
        tc_doc = [
            "# Thermal compensation (AP_InertialSensor_tempcal), before the offsets; one range per IMU:",
            "#   v -= P(Tc - r) - P(Ac - r), P(u) = (C1 u + C2 u^2 + C3 u^3) * 1e-6, Tc = clamp(T, TMIN, TMAX),",
            "#   Ac = clamp(INS_{GYR,ACC}1_CALTEMP, TMIN, TMAX), r = (INS_TCAL1_TMIN + INS_TCAL1_TMAX)/2, C1..C3 = INS_TCAL1_{GYR,ACC}{1,2,3}_*",
            "# From benchtool: m(T) = sum_k c_k (T - reference_temp_c)^k re-centred at r (binomial expansion, d = r - reference_temp_c:",
            "#   a_j = sum_{k>=j} c_k C(k,j) d^(k-j)); C_j = a_j * 1e6 in rad/s (gyro) or m/s^2 (accel); a_0 cancels in the",
            f"#   difference (the bias at the profile's {_temp(p)} stays in INS_GYROFFS/INS_ACCOFFS; CALTEMP = that temperature).",
            "#   With INS_GYR_CAL = 1 the vehicle re-learns INS_GYROFFS and INS_GYR1_CALTEMP at boot: the model then corrects from there.",
        ] + [f"#   {q}: order {mm.order}, fitted {mm.t_min_c:.2f}..{mm.t_max_c:.2f} °C" for q, mm in ms.items()] + tc_lines
    else:
        tc_doc = tc_lines or ["# No thermal model in the profile: INS_TCAL1_* are not written."]
    lines = _header(p, "ardupilot") + [
        "# ArduPilot parameters (Mission Planner .param: NAME,VALUE; MAVProxy and pymavlink read it too)",
        "# ArduPilot's correction (AP_InertialSensor_Backend, AP_Compass_Backend), sensor frame:",
        "#   gyro  = raw - INS_GYROFFS_{X,Y,Z}                          rad/s",
        "#   accel = (raw - INS_ACCOFFS_{X,Y,Z}) .* INS_ACCSCAL_{X,Y,Z}     m/s^2",
        "#   mag   = D (raw + COMPASS_OFS_{X,Y,Z}), D symmetric: diag COMPASS_DIA_*, ODI_X = xy, ODI_Y = xz, ODI_Z = yz   mGauss",
        "# From benchtool: OFFS = bias (rad/s, m/s^2), ACCSCAL = 1/(1 + accel.scale), COMPASS_OFS = -hard iron * 1000 (mGauss).",
        "# The vehicle stores float32.",
    ] + tc_doc + ([f"# Device ids from the log: {json.dumps(ids)} (INS_GYR_ID / INS_ACC_ID / COMPASS_DEV_ID must match)"]
         if ids else ["# INS_GYR_ID / INS_ACC_ID / COMPASS_DEV_ID: check that they name this sensor (IMU 1, compass 1)."]) \
        + _not_fitted(m, True) + [
        "# Left out (ArduPilot cannot hold them):",
        *([f"#   - {o}" for o in omitted] or ["#   (nothing)"]),
    ]
    params.update(tc)
    for k, v in params.items():
        lines.append(f"{k},{v!r}")
    return "\n".join(lines) + "\n", omitted


def imucal_fields(m: Model) -> dict:
    Kg = np.diag(np.diag(m.K))
    Ka = np.diag(np.diag(m.Ma))
    G = m.G_dps_per_g if m.G_dps_per_g is not None else np.zeros((3, 3))
    return {"K_a": Ka, "R_a": np.linalg.inv(Ka) @ m.Ma, "b_a": m.ba_g * G0,
            "K_g": Kg, "R_g": np.linalg.inv(Kg) @ m.K, "K_ga": G / G0, "b_g": m.b_dps}


def export_imucal(p: dict, m: Model) -> tuple[str, list]:
    omitted = _omissions_common(m, gyro_scale=True, gyro_cross=True, gsens=True, accel_cross=True, mag=False) \
        + _thermal_note(p, "imucal has no temperature model")
    f = imucal_fields(m)
    dev = p.get("device", {})
    comment = (f"benchtool export of {dev.get('model')} serial {dev.get('serial')} (profile {p.get('created')}, {_temp(p)}). "
               "Input: acc in m/s^2, gyr in deg/s (the raw unit's). imucal applies acc = R_a^-1 K_a^-1 (acc - b_a), "
               "gyr = R_g^-1 K_g^-1 (gyr - K_ga acc - b_g); benchtool's K = K_g R_g, M_a = K_a R_a, K_ga = G/9.80665. "
               + " ".join(x.lstrip("# ") for x in _not_fitted(m, False)) + " "
               + ("Left out: " + "; ".join(omitted) + "." if omitted else "Nothing left out."))
    d = {"acc_unit": "m/s^2", "gyr_unit": "deg/s", "from_acc_unit": "m/s^2", "from_gyr_unit": "deg/s",
         "comment": comment}
    d.update({k: np.asarray(v, float).tolist() for k, v in f.items()})
    d["cal_type"] = "Ferraris"
    d["_format_version"] = "2.0.0"
    return json.dumps(d, indent=4) + "\n", omitted


def imu_tk_triad(Minv: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, K, B) with T K = Minv, K diagonal, T unit-diagonal."""
    Kd = np.diag(np.diag(Minv))
    T = Minv @ np.linalg.inv(Kd)
    return T, Kd, np.asarray(b, float)


def _calib_text(T, K, B, comment: list) -> str:
    def mat(M):
        return "\n".join(" ".join(repr(float(v)) for v in row) for row in np.atleast_2d(M))

    body = mat(T) + "\n\n" + mat(K) + "\n\n" + "\n".join(repr(float(v)) for v in B) + "\n\n"
    return body + "\n".join(comment) + "\n"


def export_imu_tk(p: dict, m: Model) -> tuple[dict, list]:
    omitted = _omissions_common(m, gyro_scale=True, gyro_cross=True, gsens=False, accel_cross=True, mag=False) \
        + _thermal_note(p, "imu_tk has no temperature model")
    Tg, Kg, Bg = imu_tk_triad(np.linalg.inv(m.K), m.b_dps * D2R)
    Ta, Ka, Ba = imu_tk_triad(np.linalg.inv(m.Ma), m.ba_g * G0)
    common = [*_header(p, "imu_tk"),
              "# imu_tk CalibratedTriad: misalignment T (3x3), scale K (3x3), bias B (3), read in that order;",
              "# calibrated x = T K (raw - B). This comment follows the numbers (imu_tk's loader stops after them).",
              *_not_fitted(m, False),
              "# Left out (imu_tk cannot hold them):", *([f"#   - {o}" for o in omitted] or ["#   (nothing)"])]
    g = _calib_text(Tg, Kg, Bg, common + ["# gyro: raw and x in rad/s (rad/s = dps*pi/180); T K = K^-1 of benchtool's K."])
    a = _calib_text(Ta, Ka, Ba, common + ["# accel: raw and x in m/s^2 (= g*9.80665); T K = M_a^-1."])
    return {"gyro": g, "acc": a}, omitted


def ros_covariances(p: dict, part) -> tuple[np.ndarray, np.ndarray]:
    w = correct_rates(p, part.gyro_dps, part.accel_g) * D2R
    a = correct_accel(p, part.accel_g) * G0
    return np.cov(w, rowvar=False), np.cov(a, rowvar=False)


def export_ros(p: dict, m: Model, noise: dict, part) -> tuple[str, list]:
    cw, ca = ros_covariances(p, part)
    omitted = ["the calibration itself: sensor_msgs/Imu carries no intrinsics; publish rates corrected by "
               "benchtool apply (or a driver given these parameters)", "orientation_covariance (this unit's driver "
               "publishes no orientation: set orientation_covariance[0] = -1)"]
    lines = _header(p, "ros") + [
        "# sensor_msgs/Imu covariances (row-major 3x3, about x, y, z): angular velocity in (rad/s)^2,",
        "# linear acceleration in (m/s^2)^2; the sample covariance of the calibrated static part",
        f"# ({noise.get('source')}: {noise.get('static_part')}, {len(part)} samples at {noise.get('rate_hz'):.4f} Hz),",
        "# i.e. cov(K^-1 (w - b)) and cov(M_a^-1 (a - b_a)): the per-message noise at that rate.",
        "# At another rate f: white noise scales as noise_density^2 * f (Kalibr figures: benchtool export --format kalibr).",
        "# Left out:", *[f"#   - {o}" for o in omitted],
        "angular_velocity_covariance: [" + ", ".join(repr(float(v)) for v in cw.ravel()) + "]",
        "linear_acceleration_covariance: [" + ", ".join(repr(float(v)) for v in ca.ravel()) + "]",
        "",
    ]
    return "\n".join(lines), omitted


def mat_dict(p: dict, m: Model, cap_batch=None, noise: dict | None = None) -> dict:
    d = {"K_gyro": m.K, "Kinv_gyro": np.linalg.inv(m.K), "bias_gyro_dps": m.b_dps,
         "scale_gyro": m.gyro_scale, "cross_gyro": m.gyro_cross,
         "bias_sigma_gyro_dps": np.asarray(p["gyro"]["bias_sigma_dps"], float),
         "scale_sigma_gyro": np.asarray(p["gyro"]["scale_sigma"], float),
         "cross_sigma_gyro": np.asarray(p["gyro"]["cross_sigma"], float),
         "G_gyro_dps_per_g": m.G_dps_per_g if m.G_dps_per_g is not None else np.zeros((3, 3)),
         "M_accel": m.Ma, "bias_accel_g": m.ba_g,
         "serial": str(p["device"]["serial"]), "model": str(p["device"]["model"]),
         "created": str(p.get("created")), "temperature_c": float(p["conditions"]["temperature_c"]),
         "conventions": ("w_meas = K_gyro w + bias_gyro_dps + G_gyro_dps_per_g a (deg/s, g); "
                         "w = Kinv_gyro (w_meas - bias - G a_cal); a_meas = M_accel a + bias_accel_g (g); "
                         "m_cal = S_mag (m_meas - hard_iron_gauss) [then R_mag]; matrices act on column vectors")}
    if m.S is not None:
        d["S_mag"], d["hard_iron_gauss"] = m.S, m.h_gauss
        if m.R_mag is not None:
            d["R_mag"] = m.R_mag
    if noise is not None:
        for k, v in noise["kalibr"].items():
            if isinstance(v, (int, float)):
                d[f"kalibr_{k}"] = float(v)
    if cap_batch is not None:
        b = cap_batch
        d.update({"t_s": b.t_s, "gyro_raw_dps": b.gyro_dps, "gyro_dps": correct_rates(p, b.gyro_dps, b.accel_g),
                  "accel_raw_g": b.accel_g, "accel_g": correct_accel(p, b.accel_g),
                  "mag_raw_gauss": b.mag_gauss, "temp_c": b.temp_c})
        if m.S is not None:
            d["mag_gauss"] = correct_mag(p, b.mag_gauss)
    return d


# --- the command ---------------------------------------------------------------------------------


def build(p: dict, fmt: str, out: Path, *, noise_capture: str | None = None, topic: str = "/imu0",
          capture: str | None = None) -> Exported:
    """The files of one export (not yet written)."""
    if fmt not in FORMATS:
        raise BenchtoolError(f"unknown export format {fmt!r} (choose from {', '.join(FORMATS)})")
    m = Model.of(p)
    notes = []
    if m.carried:
        notes.append(f"the unit carries offsets in its registers ({', '.join(sorted(m.carried.get('registers', {})))}); the profile's "
                     "biases are what remains after them")
    if fmt in NEEDS_NOISE:
        noise, part = noise_of(p, noise_capture, fmt)
        for w in noise.get("warnings", []):
            notes.append(f"noise: {w}")
        if fmt == "kalibr":
            text, om = export_kalibr(p, m, noise, topic)
        else:
            text, om = export_ros(p, m, noise, part)
        return Exported({out: text}, om, notes)
    if fmt == "px4":
        text, om = export_px4(p, m)
    elif fmt == "ardupilot":
        text, om = export_ardupilot(p, m)
    elif fmt == "imucal":
        text, om = export_imucal(p, m)
    elif fmt == "imu_tk":
        texts, om = export_imu_tk(p, m)
        base = str(out)
        if base.endswith(".calib"):
            base = base[:-len(".calib")]
        return Exported({Path(f"{base}_gyro.calib"): texts["gyro"], Path(f"{base}_acc.calib"): texts["acc"]}, om, notes)
    else:  # mat
        import io

        from scipy.io import savemat

        batch = None
        if capture:
            from .capture import open_capture

            cap = open_capture(capture)
            batch = cap.decoded.batch
            if len(batch) == 0:
                raise BenchtoolError(f"capture {capture} holds no samples")
        buf = io.BytesIO()
        savemat(buf, mat_dict(p, m, batch), do_compression=True, oned_as="column")
        om = _thermal_note(p, "not in the .mat")
        return Exported({out: buf.getvalue()}, om, notes)
    return Exported({out: text}, om, notes)


def cli_export(args) -> int:
    p = load_profile(args.profiles, args.serial)
    fmt = args.format
    out = Path(args.out) if args.out else Path(DEFAULT_NAMES[fmt].format(s=args.serial))
    if getattr(args, "capture", None) and fmt != "mat":
        raise BenchtoolError("--capture is for --format mat (the calibrated samples)")
    ex = build(p, fmt, out, noise_capture=getattr(args, "noise", None), topic=getattr(args, "topic", None) or "/imu0",
               capture=getattr(args, "capture", None))
    for path in ex.files:  # every target checked before the first is written
        output_target(path, "--out")
    for path, data in ex.files.items():
        atomic_write(path, data, what="--out")
    for path in ex.files:
        print(f"wrote {path} ({fmt})")
    for o in ex.omitted:
        print(f"benchtool export: {fmt} leaves out {o}", file=sys.stderr)
    for n in ex.notes:
        print(f"note: {n}", file=sys.stderr)
    return 0
