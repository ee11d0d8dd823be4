"""The noise report: its data (JSON-ready dict) and its text."""

from __future__ import annotations

import math

import numpy as np

from .. import BenchtoolError
from ..batch import SampleBatch
from .. import sensors
from ..sensors.model import DeviceInfo, SensorModel
from .readoff import AxisNoise, axis_noise

G0 = 9.80665  # m/s^2 per g


# --- the report --------------------------------------------------------------------------------

AXES = ("x", "y", "z")


def _f(v, nd: int = 6):
    if v is None:
        return None
    v = float(v)
    return float(f"{v:.{nd}g}") if math.isfinite(v) else None


def _gyro_dict(a: AxisNoise, s: SensorModel) -> dict:
    w, b, r = a.white, a.bias, a.rrw
    d = {
        "n_samples": a.n_samples,
        "duration_s": _f(a.duration_s, 8),
        "rate_hz": _f(a.rate_hz, 8),
        "mean_dps": _f(a.mean),
        "sigma_dps": _f(a.sigma),
        "arw_deg_per_sqrt_hr": _f(60.0 * w.coef),
        "arw_ci_deg_per_sqrt_hr": [_f(60.0 * w.lo), _f(60.0 * w.hi)],
        "noise_density_dps_per_sqrt_hz": _f(w.coef),
        "arw_fit_tau_s": [_f(w.tau_range_s[0]), _f(w.tau_range_s[1])],
        "arw_fit_points": w.n_points,
        "arw_method": w.method,
        "bias_instability_dps": _f(b.adev_min),
        "bias_instability_deg_per_hr": _f(3600.0 * b.adev_min),
        "bias_instability_ci_dps": [_f(b.lo), _f(b.hi)],
        "bias_instability_tau_s": _f(b.tau_s),
        "bias_instability_reached": b.reached,
        "bias_instability_ieee952_dps": _f(b.ieee952),
        "bias_instability_ieee952_deg_per_hr": _f(3600.0 * b.ieee952),
        "rrw_status": r.status,
        "rrw_deg_per_hr_per_sqrt_hr": _f(216000.0 * r.coef) if r.coef is not None else None,
        "rrw_dps_per_sqrt_s": _f(r.coef) if r.coef is not None else None,
        "rrw_fit_tau_s": [_f(r.tau_range_s[0]), _f(r.tau_range_s[1])] if r.tau_range_s else None,
        "rrw_upper_bound_deg_per_hr_per_sqrt_hr": _f(216000.0 * r.upper_bound),
        "rrw_note": r.note,
        "vs_datasheet": {
            "arw_ratio": _f(60.0 * w.coef / s.arw_deg_per_sqrt_hr, 4),
            "bias_instability_ratio": _f(b.adev_min / s.bias_stability_dps, 4),
            "sigma_ratio": _f(a.sigma / s.output_noise_dps_rms, 4),
        },
        "allan": a.adev.to_dict(),
    }
    return d


def _accel_dict(a: AxisNoise, s: SensorModel) -> dict:
    w, b, r = a.white, a.bias, a.rrw
    return {
        "n_samples": a.n_samples,
        "duration_s": _f(a.duration_s, 8),
        "rate_hz": _f(a.rate_hz, 8),
        "mean_g": _f(a.mean),
        "sigma_g": _f(a.sigma),
        "vrw_m_per_s_per_sqrt_hr": _f(60.0 * G0 * w.coef),
        "vrw_ci_m_per_s_per_sqrt_hr": [_f(60.0 * G0 * w.lo), _f(60.0 * G0 * w.hi)],
        "noise_density_mg_per_sqrt_hz": _f(1000.0 * w.coef),
        "vrw_fit_tau_s": [_f(w.tau_range_s[0]), _f(w.tau_range_s[1])],
        "vrw_method": w.method,
        "bias_instability_mg": _f(1000.0 * b.adev_min),
        "bias_instability_ci_mg": [_f(1000.0 * b.lo), _f(1000.0 * b.hi)],
        "bias_instability_tau_s": _f(b.tau_s),
        "bias_instability_reached": b.reached,
        "bias_instability_ieee952_mg": _f(1000.0 * b.ieee952),
        "random_walk_status": r.status,
        "random_walk_mg_per_sqrt_s": _f(1000.0 * r.coef) if r.coef is not None else None,
        "random_walk_upper_bound_mg_per_sqrt_s": _f(1000.0 * r.upper_bound),
        "random_walk_note": r.note,
        "vs_datasheet": {"sigma_ratio": _f(a.sigma / s.accel_noise_g_rms, 4)},
        "allan": a.adev.to_dict(),
    }


CONVENTIONS = {
    "allan_deviation": "overlapping Allan deviation of the rate samples at octave tau = m tau0 (m = 1, 2, 4, ... "
                       "<= (N+1)/4, Stable32's stop ratio); tau0 from the bridge timestamps",
    "confidence_interval": "chi-squared, 68.3 %, Greenhall-Riley EDF with the noise type identified per tau "
                           "(lag-1 autocorrelation; carried forward where fewer than 30 averaged points)",
    "arw": "line of slope -1/2 fitted to the white-noise part (local slope -1/2 +- 0.1, near tau = 1 s), "
           "evaluated at tau = 1 s; deg/sqrt(hr) = 60 x deg/s*sqrt(s); noise density deg/s/sqrt(Hz) = sigma(1 s)",
    "bias_instability": "minimum of the Allan deviation curve (what the ADIS16405 datasheet quotes as in-run "
                        "bias stability), with its tau; *_ieee952 = minimum / 0.664 (IEEE 952 flicker "
                        "coefficient B); 'reached' false: the curve does not rise significantly after the minimum "
                        "(no later point's 95 % lower bound lies above it), so the value is an upper bound",
    "rrw": "line of slope +1/2 fitted after the minimum (local slope +1/2 +- 0.2, >= 2 points), evaluated at "
           "tau = 3 s; deg/hr/sqrt(hr) = 216000 x deg/s/sqrt(s); else 'record too short'. upper bound: "
           "the +1/2 line through the minimum, sigma_min sqrt(3 / tau_min)",
    "vrw": "accelerometer white noise as for the ARW: m/s/sqrt(hr) = 60 x 9.80665 x g*sqrt(s); "
           "mg/sqrt(Hz) = 1000 x sigma(1 s)",
}

DATASHEET = sensors.default().datasheet()  # the ADIS16405's; a capture's own: its sensor's .datasheet()


def _timing_warnings(n: int, dt_values: np.ndarray, dt_counts: np.ndarray, warns: list) -> float:
    """tau0 (s) from the timestamp steps (values and their counts), appending the gap and
    short-record warnings."""
    v = dt_values.astype(float)
    total = int(dt_counts.sum())
    cum = np.cumsum(dt_counts)

    def kth(k: int) -> float:
        return float(v[int(np.searchsorted(cum, k + 1))])

    med = kth(total // 2) if total % 2 else (kth(total // 2 - 1) + kth(total // 2)) / 2.0
    gaps = v >= 1.5 * med
    good = ~gaps
    tau0 = float(np.dot(v[good], dt_counts[good]) / dt_counts[good].sum()) * 1e-6
    if gaps.any():
        ng = int(dt_counts[gaps].sum())
        missing = int(np.dot(np.round(v[gaps] / (tau0 * 1e6)), dt_counts[gaps]) - ng)
        warns.append(f"{ng} gaps in the timestamps ({missing} samples missing): the samples are "
                     f"joined as if contiguous (the Allan deviation assumes uniform sampling)")
    if n * tau0 < 10.0:
        warns.append(f"only {n * tau0:.1f} s of static data: the long-tau figures are not meaningful")
    return tau0


def imported_device(cap) -> dict | None:
    """An imported recording's unit (model and serial from its metadata), None for a capture of a
    described model: another IMU, whose noise is compared against no datasheet figure."""
    if not getattr(cap, "is_imported", False):
        return None
    meta = getattr(cap, "meta", {}) or {}
    return {"model": meta.get("model") or "imported", "serial": meta.get("serial") or None, "source": "imported"}


def _assemble(n: int, tau0: float, temp_mean: float, temp_min: float, temp_max: float, g: dict, a: dict, *,
              source: str, where: str, warns: list, info, imported: dict | None = None) -> dict:
    s = info.sensor if info is not None else sensors.default()  # whose datasheet
    gd = {ax: _gyro_dict(v, s) for ax, v in g.items()}
    ad = {ax: _accel_dict(v, s) for ax, v in a.items()}
    if imported is not None:  # another IMU: the ADIS16405's datasheet is not its datasheet
        for d in (*gd.values(), *ad.values()):
            d["vs_datasheet"] = None
    rep = {
        "source": source,
        "static_part": where,
        "device": dict(imported) if imported is not None else (info.to_dict() if info is not None else None),
        "n_samples": n,
        "duration_s": _f(n * tau0, 8),
        "rate_hz": _f(1.0 / tau0, 8),
        "tau0_s": _f(tau0, 8),
        "temp_c_mean": _f(temp_mean, 5),
        "temp_c_range": [_f(temp_min, 5), _f(temp_max, 5)],
        "gyro": gd,
        "accel": ad,
        "datasheet": None if imported is not None else s.datasheet(),
        "conventions": CONVENTIONS,
        "warnings": warns,
    }
    rep["kalibr"] = _kalibr_values(g, a, 1.0 / tau0)
    return rep


def noise_report(batch: SampleBatch, *, source: str = "", where: str = "", warnings: list | None = None,
                 info: DeviceInfo | None = None, imported: dict | None = None) -> dict:
    """Noise figures of every gyro and accel axis of a static batch, as a JSON-ready dict.
    ``imported``: an imported recording's unit (:func:`imported_device`): no datasheet block and no
    ratios to the ADIS16405's figures."""
    warns = list(warnings or [])
    n = len(batch)
    if n < 64:
        raise BenchtoolError(f"the static part has {n} samples: too short for noise analysis (needs >= 64)")
    vals, cnts = np.unique(np.diff(batch.t_us), return_counts=True)
    tau0 = _timing_warnings(n, vals, cnts, warns)
    gyro = batch.gyro_dps
    accel = batch.accel_g
    g = {ax: axis_noise(gyro[:, i], tau0) for i, ax in enumerate(AXES)}
    a = {ax: axis_noise(accel[:, i], tau0) for i, ax in enumerate(AXES)}
    temp = batch.temp_c
    return _assemble(n, tau0, float(temp.mean()), float(temp.min()), float(temp.max()), g, a,
                     source=source, where=where, warns=warns, info=info, imported=imported)


def _kalibr_values(g: dict, a: dict, rate_hz: float) -> dict:
    """Kalibr's four numbers (largest axis: conservative) and where each comes from."""
    rad = math.pi / 180.0

    def rw(axes: dict):
        coefs = [v.rrw.coef for v in axes.values()]
        if all(c is not None for c in coefs):
            return max(coefs), "measured (+1/2 slope at tau = 3 s)"
        ub = max(v.rrw.upper_bound for v in axes.values())
        return ub, ("not observable (record too short): the upper bound from the bias instability, "
                    "sigma_min * sqrt(3 / tau_min)")

    grw, gsrc = rw(g)
    arw_, asrc = rw(a)
    return {
        "gyroscope_noise_density": max(v.white.coef for v in g.values()) * rad,
        "gyroscope_random_walk": grw * rad,
        "accelerometer_noise_density": max(v.white.coef for v in a.values()) * G0,
        "accelerometer_random_walk": arw_ * G0,
        "update_rate": rate_hz,
        "gyroscope_random_walk_source": gsrc,
        "accelerometer_random_walk_source": asrc,
    }
